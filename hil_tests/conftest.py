"""hil_tests: end-to-end tests against virtual rigs (always) and a real rig (--can CH).

    pytest hil_tests                      the SIL tests (virtual rig; SocketCAN in a small VM)
    pytest hil_tests --can can0           + the HIL tests against the rig on can0
"""

from __future__ import annotations

import pytest


def pytest_addoption(parser):
    parser.addoption("--can", default=None, help="python-can SocketCAN channel of a real rig (HIL tests)")


@pytest.fixture
def rig_channel(request):
    ch = request.config.getoption("--can")
    if not ch:
        pytest.skip("no rig attached: run with --can CH to test against real sensor mounts")
    return ch
