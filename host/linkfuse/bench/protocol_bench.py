"""Protocol benchmark: cantools decode, numpy batch decode and reassembly on one recording.

    linkfuse bench protocol [--frames 1000000]

The recording is a synthetic sled run in the protocol's own layout: 2 links of RAW (CAN FD) at
1 kHz, STATE at 1 kHz, SYNC at 1 kHz, STATUS pages at 2 Hz per node, with 0.1% of RAW frames
dropped and 0.1% duplicated. RAW rows are written through the DBC-derived structured dtype.
Each figure is the median of 3 runs, measured in this process; targets from issue #3.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from ..protocol import BatchDecoder, Frames, reassemble_raw, reassemble_state


def synthetic_recording(n_frames: int, decoder: BatchDecoder, seed: int = 1) -> tuple[Frames, int, int]:
    """The recording, and how many RAW frames were dropped and duplicated in it."""
    p = decoder.protocol
    rng = np.random.default_rng(seed)
    ticks = int(np.ceil(n_frames / 4.0)) + 1  # per tick: 2 RAW, 1 STATE, 1 SYNC (+ rare STATUS)
    kinds = np.tile(np.array([0, 1, 2, 3]), ticks)[:n_frames]  # 0/1 RAW link, 2 STATE, 3 SYNC
    tick = np.repeat(np.arange(ticks), 4)[:n_frames]
    f = Frames.empty(n_frames)
    f.t[:] = tick * 1e-3 + kinds * 1e-5
    raw_rows = kinds <= 1
    n_raw = int(raw_rows.sum())
    raw = np.zeros(n_raw, dtype=decoder.dtype("RAW"))
    rt = tick[raw_rows]
    raw["seq"] = rt % 65536
    raw["sample_time_us"] = (rt * 1000) % (1 << 32)
    for ax, val in (("accel_x", -2000), ("accel_y", 30), ("accel_z", 981), ("gyro_z", 4000), ("mag_a_x", 400),
                    ("mag_a_y", 100), ("mag_b_x", -400), ("mag_b_y", -100)):
        raw[ax] = val + rng.integers(-20, 20, n_raw)
    f.data[raw_rows] = raw.view(np.uint8).reshape(n_raw, 64)
    links = kinds[raw_rows]
    f.id[np.flatnonzero(raw_rows)[links == 0]] = p.frame_id("RAW", 1, 0)
    f.id[np.flatnonzero(raw_rows)[links == 1]] = p.frame_id("RAW", 2, 0)
    f.length[raw_rows] = 48
    f.fd[raw_rows] = True
    st_rows = kinds == 2
    st = np.zeros(int(st_rows.sum()), dtype=decoder.dtype("STATE"))
    st["seq"] = tick[st_rows] % 65536
    st["time_us"] = tick[st_rows] * 1000
    st["angle_0"] = -15708
    st["angle_1"] = rng.integers(0, 15000, len(st))
    st["n_joints"] = 2
    f.data[st_rows] = st.view(np.uint8).reshape(len(st), 64)
    f.id[st_rows] = p.frame_id("STATE", 1)
    f.length[st_rows] = 64
    f.fd[st_rows] = True
    sy_rows = kinds == 3
    sy = np.zeros(int(sy_rows.sum()), dtype=decoder.dtype("SYNC"))
    sy["sync_counter"] = tick[sy_rows]
    sy["master_time_us"] = tick[sy_rows] * 1000
    f.data[sy_rows] = sy.view(np.uint8).reshape(len(sy), 64)
    f.id[sy_rows] = p.frame_id("SYNC")
    f.length[sy_rows] = 8
    # Faults: drop 0.1% of RAW frames, duplicate 0.1%.
    raw_idx = np.flatnonzero(raw_rows)
    drop = rng.choice(raw_idx, n_raw // 1000, replace=False)
    keep = np.ones(n_frames, dtype=bool)
    keep[drop] = False
    dup = rng.choice(raw_idx, n_raw // 1000, replace=False)
    sel = np.sort(np.concatenate([np.flatnonzero(keep), dup]))
    return f.select(sel), len(drop), len(dup)


def _median_rate(fn, n: int, runs: int = 3) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return n / statistics.median(times)


def main(frames: int = 1_000_000) -> int:
    decoder = BatchDecoder()
    p = decoder.protocol
    t0 = time.perf_counter()
    rec, n_drop, n_dup = synthetic_recording(frames, decoder)
    print(f"recording: {len(rec):,} frames (synthetic sled run, 2 links FD), built in {time.perf_counter() - t0:.2f} s")

    sub = min(len(rec), 50_000)

    def cantools_decode():
        for i in range(sub):
            p.decode(int(rec.id[i]), rec.data[i, : rec.length[i]].tobytes(), bool(rec.fd[i]))

    def batch_decode():
        decoder.decode(rec, "RAW")
        decoder.decode(rec, "STATE")
        decoder.decode(rec, "SYNC")

    def reassembly():
        reassemble_raw(rec, decoder)
        reassemble_state(rec, decoder)

    r_cantools = _median_rate(cantools_decode, sub)
    r_batch = _median_rate(batch_decode, len(rec))
    r_reasm = _median_rate(reassembly, len(rec))
    res = reassemble_raw(rec, decoder).total()
    print(f"{'path':<28}{'frames/s':>14}{'target':>12}  {'vs cantools':>11}")
    print(f"{'cantools decode (per frame)':<28}{r_cantools:>14,.0f}{'':>12}  {1.0:>10.1f}x")
    print(f"{'numpy batch decode':<28}{r_batch:>14,.0f}{'5,000,000':>12}  {r_batch / r_cantools:>10.1f}x"
          f"  {'MET' if r_batch >= 5e6 else 'NOT MET'}")
    print(f"{'reassembly (RAW + STATE)':<28}{r_reasm:>14,.0f}{'1,000,000':>12}  {r_reasm / r_cantools:>10.1f}x"
          f"  {'MET' if r_reasm >= 1e6 else 'NOT MET'}")
    print(f"reassembly found: {res.samples:,} samples, {res.lost} lost, {res.duplicates} duplicates "
          f"(injected: {n_drop} dropped, {n_dup} duplicated)")
    return 0
