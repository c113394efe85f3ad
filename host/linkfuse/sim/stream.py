"""A virtual rig on the bus: a simulated sled run encoded into the protocol's frames, as the
mounts would stream it (one mount per link: node i+1 carries link i as its link 0; node 1 is the
fusion node and streams STATE from the filter it runs; SYNC from node 1's timing master; STATUS
at 2 Hz per node), with optional faults for tests.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from ..protocol import default_protocol
from ..protocol.reassembly import FLAGS as RAW_FLAGS
from .scenario import SledRun

FW_VERSION = (0, 1, 0)


@dataclass
class Faults:
    drop_every: int = 0          # drop every k-th RAW frame of node 1 (0: none)
    duplicate_every: int = 0     # send every k-th RAW frame of node 2 twice
    reset_node_at_s: float | None = None  # node 2 restarts: counters and uptime from 0
    unknown_every: int = 0       # a frame from a foreign id every k frames
    config_hash: int = 0x1F2E3D4C


def _raw_signals(run: SledRun, k: int, i: int, seq: int) -> dict:
    r = run.raw
    sig = {"seq": seq % 65536, "sample_time_us": int(r.sample_time_us[k]) % (1 << 32)}
    fl = int(r.flags[k, i])
    for bit, name in enumerate(RAW_FLAGS):
        sig[name] = (fl >> bit) & 1
    for name, arr in (("accel", r.accel), ("gyro", r.gyro), ("mag_bno", r.mag_bno), ("mag_a", r.mag_a), ("mag_b", r.mag_b)):
        for a, ax in enumerate("xyz"):
            sig[f"{name}_{ax}"] = float(arr[k, i, a])
    for ax in "xyz":
        sig[f"highg_{ax}"] = 0.0
    return sig


def rig_frames(run: SledRun, state: dict | None = None, faults: Faults | None = None, t0: float = 1.7e9):
    """(t, id, data, is_fd) tuples in send order. state: the fusion node's filter output
    (x, P_diag, status arrays from run_batch) to stream as STATE."""
    p = default_protocol()
    f = faults or Faults()
    raw = run.raw
    n = raw.accel.shape[1]
    T = len(raw.sample_time_us)
    out = []
    seq = np.zeros(n, dtype=np.int64)
    uptime_base = np.zeros(n)
    reset_done = False
    raw_count = np.zeros(n, dtype=np.int64)
    sync_msg = p.by_name["SYNC"]
    for k in range(T):
        t = t0 + raw.sample_time_us[k] * 1e-6
        if f.reset_node_at_s is not None and not reset_done and raw.t_s[k] >= f.reset_node_at_s and n > 1:
            reset_done = True
            seq[1] = 0
            uptime_base[1] = raw.t_s[k]
        out.append((t, p.frame_id("SYNC"), sync_msg.encode({"sync_counter": k, "master_time_us": int(raw.sample_time_us[k])}), False))
        for i in range(n):
            fid, data, fd = p.encode("RAW", _raw_signals(run, k, i, int(seq[i])), i + 1, 0)
            seq[i] += 1
            raw_count[i] += 1
            if i == 0 and f.drop_every and raw_count[i] % f.drop_every == 0:
                continue
            out.append((t + 1e-5 * (i + 1), fid, data, fd))
            if i == 1 and f.duplicate_every and raw_count[i] % f.duplicate_every == 0:
                out.append((t + 1e-5 * (i + 1) + 1e-6, fid, data, fd))
        if state is not None:
            x, pd_, st = state["x"][k], state["P_diag"][k], int(state["status"][k]) & 0xFFFF
            sig = {"seq": k % 65536, "time_us": int(raw.sample_time_us[k]) % (1 << 32), "status": st, "block": 0,
                   "n_joints": n}
            for j in range(6):
                if j < n:
                    sig.update({f"angle_{j}": float(np.clip(x[j], -3.2767, 3.2767)),
                                f"rate_{j}": float(np.clip(x[n + j], -65.5, 65.5)),
                                f"angle_std_{j}": float(min(np.sqrt(max(pd_[j], 0)), 0.65)),
                                f"rate_std_{j}": float(min(np.sqrt(max(pd_[n + j], 0)), 6.5))})
                else:
                    sig.update({f"angle_{j}": 0.0, f"rate_{j}": 0.0, f"angle_std_{j}": 0.0, f"rate_std_{j}": 0.0})
            fid, data, fd = p.encode("STATE", sig, 1)
            out.append((t + 5e-5, fid, data, fd))
        if k % 500 == 0:  # STATUS at 2 Hz, all pages
            for i in range(n):
                up = int((raw.t_s[k] - uptime_base[i]) * 1000) + 1000 * (i + 1) * (0 if (reset_done and i == 1) else 1)
                pages = [dict(page=0, node_id=i + 1, fw_major=FW_VERSION[0], fw_minor=FW_VERSION[1], fw_patch=FW_VERSION[2],
                              mode=1, temperature_C=25, reset_cause=0 if not (reset_done and i == 1) else 1),
                         dict(page=1, config_hash=f.config_hash, link_mask=1, n_joints=n if i == 0 else 0, role=5 if i == 0 else 4),
                         dict(page=2, uptime_ms=up, sample_rate_hz=1000, bus_errors=0),
                         dict(page=3, samples_taken=int(seq[i]), samples_dropped=0, can_tx_overruns=0),
                         dict(page=4, i2c_errors=0, spi_errors=0, bus_off_count=0)]
                for pg in pages:
                    fid, data, fd = p.encode("STATUS", pg, i + 1)
                    out.append((t + 2e-4, fid, data, fd))
        if f.unknown_every and k % f.unknown_every == 0:
            out.append((t + 3e-4, 0x7F0, bytes(8), False))
    return out


class RigSender(threading.Thread):
    """Sends rig frames on a python-can bus, optionally paced (rate 1 = real time, 0 = flat out)."""

    def __init__(self, bus, frames, rate: float = 0.0, start_delay_s: float = 0.0) -> None:
        super().__init__(daemon=True)
        self.bus, self.frames, self.rate, self.start_delay_s = bus, frames, rate, start_delay_s
        self.sent = 0
        self.error: Exception | None = None

    def run(self) -> None:
        import can

        time.sleep(self.start_delay_s)
        t_wall0 = time.monotonic()
        t_log0 = self.frames[0][0] if self.frames else 0.0
        try:
            for t, fid, data, fd in self.frames:
                if self.rate > 0:
                    delay = t_wall0 + (t - t_log0) / self.rate - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                self.bus.send(can.Message(timestamp=t, arbitration_id=fid, data=data, is_fd=fd, bitrate_switch=fd,
                                          is_extended_id=False))
                self.sent += 1
        except Exception as exc:  # noqa: BLE001 - reported to the test
            self.error = exc


def write_sensor_stream(run: SledRun, path, ticks: int | None = None) -> int:
    """Per-tick sensor readings for the virtual mount (firmware/virtual): one line per tick,
    'time_us' then per link accel xyz, gyro xyz, mag_bno xyz, mag_a xyz, mag_b xyz (sensor axes,
    physical units) and the RAW flags. Returns the number of ticks written."""
    r = run.raw
    T = len(r.sample_time_us) if ticks is None else min(ticks, len(r.sample_time_us))
    n = r.accel.shape[1]
    with open(path, "w") as f:
        f.write(f"# linkfuse sensor stream: {T} ticks, {n} links\n")
        for k in range(T):
            cells = [str(int(r.sample_time_us[k]))]
            for i in range(n):
                for arr in (r.accel, r.gyro, r.mag_bno, r.mag_a, r.mag_b):
                    cells += [f"{v:.6g}" for v in arr[k, i]]
                cells.append(str(int(r.flags[k, i])))
            f.write(" ".join(cells) + "\n")
    return T
