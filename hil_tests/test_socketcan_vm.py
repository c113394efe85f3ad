"""SIL, end to end through real SocketCAN: `host/capture.py --can vcan0` inside a small VM
(../shared/tools/vcan-vm: Debian's kernel with vcan0, CAN FD) while a virtual rig streams a
simulated sled run on vcan0.

Conventions: one mount per link (node i+1 = link i), CAN FD, reduced rate (250 ticks/s; the VM
runs Python by software emulation). What this proves: the SocketCAN FD path of the capture
(python-can socketcan, the same command a lab runs) records every frame, reassembles every sample
with nothing lost, and writes a readable session.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VCAN_VM = ROOT.parent / "shared" / "tools" / "vcan-vm"


@pytest.mark.skipif(not VCAN_VM.exists(), reason="no ../shared/tools/vcan-vm on this machine")
def test_capture_over_socketcan_fd_in_a_vm():
    work = ROOT / "hil_tests" / ".work"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    # The rig's frames, made on the host (fast), replayed inside the VM onto vcan0.
    from linkfuse.capture.candump import CandumpWriter
    from linkfuse.sim.scenario import sled_run
    from linkfuse.sim.stream import rig_frames

    run = sled_run(1.43, "uniform", seed=1)
    frames = [f for f in rig_frames(run) if 0x100 <= f[1] < 0x200 or f[1] >= 0x700][:1200]
    w = CandumpWriter(work / "rig.log")
    for f in frames:
        w.write(*f)
    w.close()
    script = textwrap.dedent(f"""
        import subprocess, sys, threading, time
        import can
        cap = subprocess.Popen([sys.executable, "{ROOT / 'host' / 'capture.py'}", "--can", "vcan0",
                                "--session", "session", "--duration", "25", "--quiet", "--discover", "0.5"])
        time.sleep(6.0)  # python starts slowly under emulation
        bus = can.Bus(interface="socketcan", channel="vcan0", fd=True)
        for msg in can.LogReader("rig.log"):
            bus.send(can.Message(arbitration_id=msg.arbitration_id, data=msg.data, is_fd=msg.is_fd,
                                 bitrate_switch=msg.is_fd, is_extended_id=False))
            time.sleep(0.004)
        bus.shutdown()
        sys.exit(cap.wait(timeout=300))
    """)
    (work / "run.py").write_text(script)
    # The guest hides the host's /tmp, /run and /var/tmp: a checkout (and its venv) there must be
    # shown explicitly.
    hidden = ("/tmp/", "/run/", "/var/tmp/")
    extra = ["--rw", str(ROOT)] if str(ROOT).startswith(hidden) else []
    venv = Path(sys.prefix).resolve()
    if str(venv).startswith(hidden) and ROOT not in venv.parents:
        extra += ["--ro", str(venv)]
    r = subprocess.run([str(VCAN_VM), *extra, "--workdir", str(work), "--timeout", "420", "--", sys.executable, "run.py"],
                       capture_output=True, text=True, timeout=600)
    if r.returncode != 0 and "kvm" not in r.stderr.lower() and "qemu" in r.stderr.lower() and "not found" in r.stderr.lower():
        pytest.skip(f"vcan-vm could not start a VM here: {r.stderr[-300:]}")
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-2000:])
    man = json.loads((work / "session" / "manifest.json").read_text())
    t = man["tables"]
    assert t["frames"] == len(frames)
    n_raw = sum(1 for f in frames if 0x100 <= f[1] < 0x200)
    assert t["raw_samples"] == n_raw
    assert all(v["lost"] == 0 and v["duplicates"] == 0 for v in t["loss"].values())
    assert man["bus"]["source"] == "vcan0" and man["bus"]["fd"] is True
