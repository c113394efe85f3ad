"""A simulated sled run: rig physics + field + sensors, in one call."""

from __future__ import annotations

from dataclasses import dataclass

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
