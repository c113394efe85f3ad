"""Magnetic field of the sled scene: Earth's field plus ferrous blocks on the platform.

Each block is a magnetic dipole at its centre, moving with the platform: an induced moment
m = V * chi_eff / mu0 * B_earth (chi_eff = 3 for a highly permeable sphere, the demagnetisation
limit) plus a remanent moment. The field is evaluated at each magnetometer's own position, so the
two chips of a coupled pair (2 cm apart) see slightly different fields.

Scenario values (not datasheet values): Earth's field of a mid-latitude site, 48 uT total,
inclination 65 deg, magnetic north 30 deg from the rail's x axis; two 2.5 kg steel blocks (remanence
0.5 A m^2, the order of a mildly magnetised mild-steel part) beside the arm's swing, as in Fig. 6.10.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MU0 = 4e-7 * np.pi
STEEL_DENSITY = 7850.0


def earth_field_uT(total_uT: float = 48.0, inclination_deg: float = 65.0, north_deg: float = 30.0) -> np.ndarray:
    inc = np.radians(inclination_deg)
    h = total_uT * np.cos(inc)
    return np.array([h * np.cos(np.radians(north_deg)), h * np.sin(np.radians(north_deg)), -total_uT * np.sin(inc)])


@dataclass
class Block:
    pos_platform_m: tuple[float, float, float]  # centre, platform frame (= world at s = 0)
    mass_kg: float = 2.5
    remanent_A_m2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    chi_eff: float = 3.0

    def moment_A_m2(self, b_earth_uT: np.ndarray) -> np.ndarray:
        volume = self.mass_kg / STEEL_DENSITY
        return volume * self.chi_eff / MU0 * (b_earth_uT * 1e-6) + np.asarray(self.remanent_A_m2)


@dataclass
class FieldModel:
    earth_uT: np.ndarray = field(default_factory=earth_field_uT)
    blocks: list[Block] = field(default_factory=list)

    def at(self, pos_world_m: np.ndarray, platform_s_m: np.ndarray) -> np.ndarray:
        """Field (uT, world frame) at positions (..., 3) with the platform at s (...)."""
        pos = np.asarray(pos_world_m, dtype=float)
        b = np.broadcast_to(self.earth_uT, pos.shape).copy()
        for blk in self.blocks:
            m = blk.moment_A_m2(self.earth_uT)
            centre = np.asarray(blk.pos_platform_m)[None] + np.stack(
                [np.asarray(platform_s_m), np.zeros_like(platform_s_m), np.zeros_like(platform_s_m)], axis=-1)
            r = pos - centre.reshape(pos.shape)
            d = np.linalg.norm(r, axis=-1, keepdims=True)
            rh = r / d
            b += 1e6 * MU0 / (4 * np.pi) * (3 * np.sum(m * rh, axis=-1, keepdims=True) * rh - m) / d ** 3
        return b


def uniform_field() -> FieldModel:
    return FieldModel()


def nonuniform_field() -> FieldModel:
    """Two steel blocks on the platform just outside the arm's swept half-disc (radius 0.5 m
    around the base): link 2's magnetometers see the horizontal field turn by -30..+18 deg and
    its magnitude vary 11-24 uT along the swing; link 1's by about 1 deg."""
    return FieldModel(blocks=[
        Block((0.55, -0.35, 0.0), remanent_A_m2=(0.3, 0.4, 0.0)),
        Block((0.30, 0.60, 0.0), remanent_A_m2=(-0.4, 0.2, 0.0)),
    ])
