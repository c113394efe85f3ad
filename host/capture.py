#!/usr/bin/env python3
"""Record the linkfuse CAN stream: `host/capture.py --can can0` (see --help).

Works from a checkout after the README's setup (the `linkfuse` package installed in the venv)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from linkfuse.capture.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
