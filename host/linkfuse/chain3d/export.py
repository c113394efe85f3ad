"""Export of estimated 3D chain motion for biomechanics tools: C3D (read by Visual3D, OpenSim's
tools, Mokka, MATLAB/Python ezc3d) with every segment marker as a point, and the joint angles
(hinge/two-axis angles, ball rotation vectors) as analog channels at the IMU rate.

    write_c3d("run.c3d", chain, t_s, R_ref, p_ref, phis, point_rate_hz=250)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .fusion3d import _angles_of, marker_positions
from .rigfile import Chain
from .sim import _log


def joint_channels(chain: Chain, phis: np.ndarray) -> dict[str, np.ndarray]:
    """Joint angles in degrees per coordinate: hinge/two-axis angles, ball rotation vector
    (relative to the joint's rest frame, i.e. Phi itself)."""
    out = {}
    for j, s in enumerate(chain.segments):
        if s.joint == "ball":
            v = np.degrees(_log(phis[:, j]))
            for k, ax in enumerate("XYZ"):
                out[f"{s.name}_rv{ax}"] = v[:, k]
        else:
            q = np.degrees(_angles_of(s, phis[:, j]))
            for k in range(s.dof):
                out[f"{s.name}_q{k + 1}"] = q[:, k]
    return out


def write_c3d(path: str | Path, chain: Chain, t_s: np.ndarray, R_ref: np.ndarray, p_ref: np.ndarray,
              phis: np.ndarray, point_rate_hz: float = 250.0) -> Path:
    """Markers (mm, as C3D readers expect) at point_rate_hz, decimated from the filter's rate, and
    the joint angles as analog channels at the filter's rate (an integer multiple of the point
    rate)."""
    try:
        import ezc3d
    except ImportError as e:  # optional dependency: pip install "linkfuse[export]"
        raise RuntimeError("C3D export needs ezc3d: pip install 'linkfuse[export]'") from e
    rate = 1.0 / float(np.median(np.diff(t_s)))
    step = max(1, int(round(rate / point_rate_hz)))
    n_frames = len(t_s) // step
    idx = np.arange(n_frames) * step
    markers = marker_positions(chain, R_ref[idx], p_ref[idx], phis[idx])
    names = list(markers)
    pts = np.zeros((4, len(names), n_frames))
    for k, n in enumerate(names):
        pts[:3, k] = 1000.0 * markers[n].T
        pts[3, k] = 1.0
    ch = joint_channels(chain, phis[: n_frames * step])
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [rate / step]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = names
    c3d["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c3d["data"]["points"] = pts
    c3d["parameters"]["ANALOG"]["RATE"]["value"] = [rate]
    c3d["parameters"]["ANALOG"]["LABELS"]["value"] = list(ch)
    c3d["parameters"]["ANALOG"]["UNITS"]["value"] = ["deg"] * len(ch)
    c3d["data"]["analogs"] = np.stack([ch[k] for k in ch])[None].astype(float)
    path = Path(path)
    c3d.write(str(path))
    return path
