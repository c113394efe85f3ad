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

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
VCAN_VM = ROOT.parent / "shared" / "tools" / "vcan-vm"


def _vm(work: Path, script: str, timeout_s: int = 420):
    """Runs script (as run.py in work) with the project's Python inside the vcan VM; skips when
    no VM can start here."""
    (work / "run.py").write_text(script)
    # The guest hides the host's /tmp, /run and /var/tmp: a checkout (and its venv) there must be
    # shown explicitly.
    hidden = ("/tmp/", "/run/", "/var/tmp/")
    extra = ["--rw", str(ROOT)] if str(ROOT).startswith(hidden) else []
    venv = Path(sys.prefix).resolve()
    if str(venv).startswith(hidden) and ROOT not in venv.parents:
        extra += ["--ro", str(venv)]
    r = subprocess.run([str(VCAN_VM), *extra, "--workdir", str(work), "--timeout", str(timeout_s), "--",
                        sys.executable, "run.py"], capture_output=True, text=True, timeout=timeout_s + 180)
    if r.returncode != 0 and "kvm" not in r.stderr.lower() and "qemu" in r.stderr.lower() and "not found" in r.stderr.lower():
        pytest.skip(f"vcan-vm could not start a VM here: {r.stderr[-300:]}")
    return r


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
    r = _vm(work, script)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-2000:])
    man = json.loads((work / "session" / "manifest.json").read_text())
    t = man["tables"]
    assert t["frames"] == len(frames)
    n_raw = sum(1 for f in frames if 0x100 <= f[1] < 0x200)
    assert t["raw_samples"] == n_raw
    assert all(v["lost"] == 0 and v["duplicates"] == 0 for v in t["loss"].values())
    assert man["bus"]["source"] == "vcan0" and man["bus"]["fd"] is True



@pytest.mark.skipif(not VCAN_VM.exists(), reason="no ../shared/tools/vcan-vm on this machine")
def test_virtual_mounts_as_separate_processes_on_socketcan_and_one_killed(tmp_path):
    """Two virtual mount processes on vcan0 (node 1: fusion node and timing master; node 2 samples
    on node 1's SYNC), captured by `host/capture.py --can vcan0 --start`; node 2's process is
    SIGKILLed mid-run. The capture keeps node 1 whole, reports node 2 silent with nothing lost
    before it died, and the fusion node streams STATE to the end (stepping without link 2)."""
    import os

    pio = os.environ.get("PIO") or shutil.which("pio")
    program = ROOT / ".pio" / "build" / "virtual_mount" / "program"
    if pio:
        b = subprocess.run([pio, "run", "-e", "virtual_mount"], cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert b.returncode == 0, b.stdout[-2000:] + b.stderr[-2000:]
    if not program.exists():
        pytest.skip("no PlatformIO to build the virtual mount (pio run -e virtual_mount)")
    from linkfuse.capture.session import load_table
    from linkfuse.sim.scenario import sled_run
    from linkfuse.sim.stream import write_sensor_stream

    work = ROOT / "hil_tests" / ".work-mp"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    run = sled_run(1.43, "uniform", seed=4)
    ticks = write_sensor_stream(run, work / "stream.txt", ticks=1000)
    kill_after_frames = 2500  # in the capture's raw.log: about tick 500
    script = textwrap.dedent(f"""
        import os, signal, subprocess, sys, time
        prog, stream = "{program}", "stream.txt"
        common = ["--sensors", stream, "--socketcan", "vcan0", "--idle-exit", "8"]
        m1 = subprocess.Popen([prog, *common, "--nodes", "1", "--pace", "150"])
        m2 = subprocess.Popen([prog, *common, "--nodes", "2"])
        cap = subprocess.Popen([sys.executable, "{ROOT / 'host' / 'capture.py'}", "--can", "vcan0",
                                "--session", "session", "--start", "--stop", "--duration", "30", "--quiet",
                                "--discover", "1.0"])
        killed_at = None
        while cap.poll() is None:
            time.sleep(0.05)
            try:
                n = sum(1 for _ in open("session/raw.log"))
            except OSError:
                continue
            if killed_at is None and n >= {kill_after_frames}:
                m2.send_signal(signal.SIGKILL)
                killed_at = n
        open("killed_at.txt", "w").write(str(killed_at))
        m1.terminate()
        sys.exit(cap.returncode)
    """)
    r = _vm(work, script)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-2000:])
    assert (work / "killed_at.txt").read_text() != "None", "node 2 was never killed: the stream did not start"
    man = json.loads((work / "session" / "manifest.json").read_text())
    t = man["tables"]
    loss = t["loss"]
    assert (loss["1/0"]["samples"], loss["1/0"]["lost"], loss["1/0"]["duplicates"]) == (ticks, 0, 0)
    n2 = loss["2/0"]["samples"]
    assert 100 < n2 < ticks - 100 and loss["2/0"]["lost"] == 0 and loss["2/0"]["duplicates"] == 0
    assert "2" in t["silent_nodes_s"] and "1" not in t["silent_nodes_s"]
    assert t["state_samples"] >= ticks - 2  # the fusion node steps past the dead mount
    st = load_table(work / "session", "state")
    order = np.argsort(st["time_us"])
    q = np.stack([st["angle_0"][order], st["angle_1"][order]], axis=1)
    assert np.all(np.isfinite(q))
    # while both mounts lived, node 2's samples reached the fusion node: STATE follows the truth
    k_alive = n2 - 20
    truth = run.raw.truth_q[:len(q)]
    rmse = np.degrees(np.sqrt(np.mean((q[:k_alive] - truth[:k_alive]) ** 2, axis=0)))
    assert np.all(rmse < 3.0), rmse
