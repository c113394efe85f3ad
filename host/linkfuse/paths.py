"""Where the project's shared files are (the protocol folder `shared/` of the checkout)."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]


def shared_file(name: str) -> Path:
    """A file of the project's shared/ folder; LINKFUSE_SHARED overrides the folder."""
    base = Path(os.environ.get("LINKFUSE_SHARED", REPO_ROOT / "shared"))
    path = base / name
    if not path.exists():
        raise FileNotFoundError(f"{path} not found (set LINKFUSE_SHARED to the protocol folder)")
    return path
