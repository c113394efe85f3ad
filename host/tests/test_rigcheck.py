"""Rig checks (linkfuse.rigcheck) on sessions built from a simulated sled run: a healthy rig passes
every check, and each fault a check exists for is found: a missing node, a link sampling slow, a
noisy sensor in the still phase, a link whose gyroscope shows no swing, no fusion output.
(hil_tests run the same checks on the virtual mounts and, with --can, on a real rig.)"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from linkfuse import rigcheck
from linkfuse.capture.candump import CandumpWriter
from linkfuse.capture.session import build_tables
from linkfuse.fusion import run_ekf
from linkfuse.protocol import default_protocol
from linkfuse.sim.scenario import sled_run
from linkfuse.sim.stream import rig_frames

STILL = (0.05, 0.45)   # the latched rest (0.5 s) of the simulated run
SWING = (0.6, 1.6)


@pytest.fixture(scope="module")
def run():
    return sled_run(1.83, "uniform", seed=3)


def session(tmp_path, run, name, with_state=True, keep=None):
    state = None
    if with_state:
        state = run_ekf(run.raw, run.rig, run.suite, "proposed+rest").raw_out
    frames = rig_frames(run, state=state)
    if keep is not None:
        frames = [f for i, f in enumerate(frames) if keep(i, f)]
    d = tmp_path / name
    d.mkdir()
    w = CandumpWriter(d / "raw.log")
    for t, fid, data, fd in frames:
        w.write(t, fid, data, fd)
    w.close()
    return d, build_tables(d)


def test_a_healthy_simulated_rig_passes_every_check(run, tmp_path):
    d, summary = session(tmp_path, run, "ok")
    assert rigcheck.check_nodes(summary, expected_nodes=2) == []
    assert rigcheck.check_rates(d) == []
    rates = rigcheck.achieved_rates(d)
    assert set(rates) == {"1/0", "2/0"}
    assert all(abs(r["rate_hz"] - 1000) < 5 for r in rates.values())
    assert rigcheck.check_static_noise(d, *STILL) == []
    # the measured noise is the simulated datasheet noise: within a factor of the limit, not zero
    lim = {x.triad: x.rms for x in rigcheck.noise_limits()}
    gyro_sd = rigcheck.static_noise(d, *STILL)["1/0"]["gyro"]
    assert np.all(gyro_sd > 0.2 * lim["gyro"] / rigcheck.NOISE_MARGIN)
    assert rigcheck.check_swing(d, *SWING) == []


def test_each_fault_is_found(run, tmp_path):
    assert rigcheck.check_nodes({"nodes": {"1": {"firmware": "0.1.0"}}, "node_resets": {}}, 2)
    assert rigcheck.check_nodes({"nodes": {"1": {"firmware": "0.1.0"}, "2": {"firmware": "0.2.0"}},
                                 "node_resets": {"2": 1}}, 2, firmware="0.1.0") != []

    # node 2 loses every 20th RAW sample: its achieved rate is 5 % low
    raw_id = default_protocol().frame_id("RAW", 2, 0)
    raw_count = {"n": 0}

    def drop(i, f):
        if f[1] != raw_id:
            return True
        raw_count["n"] += 1
        return raw_count["n"] % 20 != 0
    d, _ = session(tmp_path, run, "slow", with_state=False, keep=drop)
    found = rigcheck.check_rates(d)
    assert len(found) == 1 and found[0].startswith("2/0"), found

    # a noisy gyroscope on link 1 during the still phase
    noisy = copy.deepcopy(run)
    rest = noisy.raw.t_s < 0.5
    rng = np.random.default_rng(0)
    noisy.raw.gyro[rest, 0, :] += rng.normal(0, 0.05, (rest.sum(), 3))
    d, _ = session(tmp_path, noisy, "noisy", with_state=False)
    found = rigcheck.check_static_noise(d, *STILL)
    assert len(found) == 1 and found[0].startswith("1/0 gyro"), found

    # link 2's gyroscope dead-flat (stuck part), and no STATE: both reported
    flat = copy.deepcopy(run)
    flat.raw.gyro[:, 1, :] = 0.0
    d, _ = session(tmp_path, flat, "flat", with_state=False)
    found = rigcheck.check_swing(d, *SWING)
    assert any(f.startswith("2/0: gyroscope peak") for f in found), found
    assert any("no STATE" in f for f in found), found
