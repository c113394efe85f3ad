"""Offline re-fusion benchmark: link-samples/s of the firmware's filter through the binding, the
RTS smoother's cost, and VQF's batch rate on the same data, measured in one run.

    linkfuse bench refuse

Data: a simulated 2.1 m/s sled run (2 links, 1 kHz) repeated 20 times end to end (60k ticks,
120k link-samples). Medians of 3 runs.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from .. import _core
from ..analysis.refuse import rts_smooth
from ..fusion import SENSOR_SETS, filter_inputs, rig_params
from ..sim.scenario import sled_run
from ..sim.sensors import apply_calibration


def main(reps: int = 20) -> int:
    from vqf import VQF

    run = sled_run(2.1, "nonuniform", seed=0)
    g, a, ma, mb, fl, dt = filter_inputs(run.raw)
    tile = lambda x: np.ascontiguousarray(np.concatenate([x] * reps))  # noqa: E731
    g, a, ma, mb, fl, dt = map(tile, (g, a, ma, mb, fl, dt))
    n_ls = g.shape[0] * g.shape[1]
    print(f"data: {g.shape[0]:,} ticks x {g.shape[1]} links = {n_ls:,} link-samples")
    rows = []
    for method in ("conventional", "proposed"):
        p = rig_params(run.rig, run.suite)
        p["sensors"] = {**p["sensors"], **SENSOR_SETS[method]}
        times = []
        for _ in range(3):
            f = _core.PlanarEkf2(p)
            t0 = time.perf_counter()
            f.run_batch(g, a, ma, mb, fl, dt)
            times.append(time.perf_counter() - t0)
        rows.append((f"our filter ({method})", n_ls / statistics.median(times)))
    p = rig_params(run.rig, run.suite)
    p["sensors"] = {**p["sensors"], **SENSOR_SETS["conventional"]}
    sm_times, st_times = [], []
    for _ in range(3):
        f = _core.PlanarEkf2(p)
        t0 = time.perf_counter()
        out = f.run_batch(g, a, ma, mb, fl, dt, store_smoother=True)
        t1 = time.perf_counter()
        rts_smooth(out, 2)
        t2 = time.perf_counter()
        st_times.append(t1 - t0)
        sm_times.append(t2 - t1)
    rows.append(("filter storing smoother data", n_ls / statistics.median(st_times)))
    rows.append(("RTS smoother (numpy)", n_ls / statistics.median(sm_times)))
    mags = [np.ascontiguousarray(tile(apply_calibration(run.raw.mag_a[:, i], run.raw.calibration[i]["mag_a"])))
            for i in range(2)]
    vt = []
    for _ in range(3):
        t0 = time.perf_counter()
        for i in range(2):
            VQF(1e-3).updateBatch(np.ascontiguousarray(g[:, i]), np.ascontiguousarray(a[:, i]), mags[i])
        vt.append(time.perf_counter() - t0)
    r_vqf = n_ls / statistics.median(vt)
    rows.append(("VQF batch (9D, per link)", r_vqf))
    print(f"{'path':<32}{'link-samples/s':>16}{'vs VQF':>9}")
    for name, r in rows:
        print(f"{name:<32}{r:>16,.0f}{r / r_vqf:>8.2f}x")
    best = rows[0][1]
    print(f"target >= 1,000,000 link-samples/s for offline re-fusion: {'MET' if best >= 1e6 else 'NOT MET'} "
          f"({best:,.0f}, conventional)")
    return 0
