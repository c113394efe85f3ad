"""A simulated sled run: rig physics + field + sensors, in one call."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .field import FieldModel, nonuniform_field, uniform_field
from .rig import RigSpec, RigTruth, simulate_rig
from .sensors import RawRecording, SensorSuite, simulate_sensors

THESIS_SPEEDS = (1.43, 1.83, 2.1)


@dataclass
class SledRun:
    v_target: float
    field_name: str
    seed: int
    truth: RigTruth
    raw: RawRecording
    rig: RigSpec
    suite: SensorSuite
    field: FieldModel


def field_by_name(name: str) -> FieldModel:
    if name == "uniform":
        return uniform_field()
    if name == "nonuniform":
        return nonuniform_field()
    raise ValueError(f"unknown field '{name}' (uniform, nonuniform)")


def sled_run(v_collision: float, field_name: str = "uniform", seed: int = 0, rig: RigSpec | None = None,
             suite: SensorSuite | None = None) -> SledRun:
    rig = rig or RigSpec()
    suite = suite or SensorSuite()
    fm = field_by_name(field_name)
    truth = simulate_rig(rig, v_collision)
    raw = simulate_sensors(truth, fm, suite, seed=seed)
    return SledRun(v_collision, field_name, seed, truth, raw, rig, suite, fm)


def arm_motion_truth(rig: RigSpec, duration_s: float = 30.0, rest_s: float = 1.0, out_rate_hz: float = 10_000.0,
                     amplitude_deg=(80.0, 70.0), freq_hz=(0.2, 0.31)) -> RigTruth:
    """A slow, arm-like motion with the platform at rest: after rest_s on the stops, every joint
    swings smoothly between its stop and amplitude_deg from it, q_i = q0_i + A_i (1 - cos(2 pi
    f_i t')) / 2, incommensurate frequencies so the links sweep the field in many combinations.
    Peak rates about 1 rad/s: little centripetal signal for DMF, and long enough for gyro drift to
    matter; the links move through the steel blocks' field gradient."""
    n = len(rig.links)
    t = np.arange(0.0, rest_s + duration_s, 1.0 / out_rate_hz)
    tp = np.clip(t - rest_s, 0.0, None)
    moving = (t > rest_s).astype(float)
    q = np.empty((len(t), n))
    qd = np.empty_like(q)
    qdd = np.empty_like(q)
    for i, link in enumerate(rig.links):
        a = np.radians(amplitude_deg[i % len(amplitude_deg)])
        a = min(a, 0.98 * (link.q_max_rad - link.q0_rad))  # inside the joint's range
        w = 2 * np.pi * freq_hz[i % len(freq_hz)]
        q[:, i] = link.q0_rad + a * (1 - np.cos(w * tp)) / 2
        qd[:, i] = moving * a * w * np.sin(w * tp) / 2
        qdd[:, i] = moving * a * w * w * np.cos(w * tp) / 2
    z = np.zeros(len(t))
    return RigTruth(t=t, s=z, sd=z.copy(), sdd=z.copy(), q=q, qd=qd, qdd=qdd, t_release=rest_s, t_impact=rest_s,
                    v_collision=0.0, spec=rig)


def arm_run(field_name: str = "nonuniform", seed: int = 0, duration_s: float = 30.0, rig: RigSpec | None = None,
            suite: SensorSuite | None = None) -> SledRun:
    """The slow arm-like scenario (arm_motion_truth) with the same sensors and fields as the sled runs."""
    rig = rig or RigSpec()
    suite = suite or SensorSuite()
    fm = field_by_name(field_name)
    truth = arm_motion_truth(rig, duration_s)
    raw = simulate_sensors(truth, fm, suite, seed=seed)
    return SledRun(0.0, field_name, seed, truth, raw, rig, suite, fm)
