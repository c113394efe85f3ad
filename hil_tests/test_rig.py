"""HIL: the rig checks and the SIL checks against real sensor mounts.

    pytest hil_tests/test_rig.py --can can0 [--interface socketcan] [--rig-nodes 2] [--guided] -s

Skipped, with the reason, when no rig is given (--can). What it checks on the rig: every mount
answers (STATUS, one firmware, no resets), each link samples at its configured rate (within 1 %),
no sample is lost or duplicated, the static noise of every sensor is within twice the datasheet's
typical figure while the rig is still, configuration commands are refused while streaming, and
(--guided, the operator swings the arm when asked) every link's gyroscope and the fused joint
angles show the swing. The same checks run on the virtual mounts in CI
(test_virtual_mount.py::test_virtual_mounts_stream_a_sled_run_through_slcan).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from linkfuse import rigcheck
from linkfuse.capture.candump import read_log
from linkfuse.capture.live import capture, send_command
from linkfuse.protocol import BatchDecoder


def _say(capsys, text: str) -> None:
    with capsys.disabled():
        print(f"\n[rig] {text}", flush=True)


def test_rig_mounts_rates_loss_and_static_noise(rig_bus, request, capsys, tmp_path):
    nodes = request.config.getoption("--rig-nodes")
    _say(capsys, "keep the rig still (latched, nobody touching it) for the next 4 s")
    time.sleep(1.0)
    decoder = BatchDecoder()
    # a configuration change during streaming must be refused by every mount
    threading.Timer(2.0, lambda: send_command(rig_bus, decoder, "SET_RATE", token=41, arg=500)).start()
    summary = capture(rig_bus, tmp_path / "still", quiet=True, discover_s=1.0, start=True, stop_after=True,
                      duration=3.0)
    findings = rigcheck.check_nodes(summary, nodes)
    findings += rigcheck.check_rates(tmp_path / "still")
    findings += rigcheck.check_static_noise(tmp_path / "still", 0.2, 2.8)
    for key, st in summary["loss"].items():
        if st["lost"] or st["duplicates"]:
            findings.append(f"{key}: {st['lost']} lost, {st['duplicates']} duplicated samples")
    acks = decoder.decode(read_log(tmp_path / "still" / "raw.log"), "ACK")
    refused = int(np.sum((acks["token"] == 41) & (acks["result"] == 1)))
    if refused != nodes:
        findings.append(f"SET_RATE while streaming: {refused} of {nodes} mounts refused it (REFUSED_STREAMING)")
    assert findings == [], "\n".join(findings)


def test_rig_guided_swing(rig_bus, request, capsys, tmp_path):
    if not request.config.getoption("--guided"):
        pytest.skip("guided check: run with --guided -s and swing the arm when asked")
    _say(capsys, "in 2 s: release / swing the arm through its range for about 5 s, then let it rest")
    time.sleep(2.0)
    summary = capture(rig_bus, tmp_path / "swing", quiet=True, discover_s=0.5, start=True, stop_after=True,
                      duration=7.0)
    findings = rigcheck.check_nodes(summary, request.config.getoption("--rig-nodes"))
    findings += rigcheck.check_swing(tmp_path / "swing", 0.5, 6.5)
    assert findings == [], "\n".join(findings)
