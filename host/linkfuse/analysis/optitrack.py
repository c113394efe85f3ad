"""Import of OptiTrack Motive CSV exports (formats 1.21-1.24), gap filling, and the planar rig's
joint angles from rigid bodies.

What real files look like is in ../shared/docs/optitrack.md: a key/value line, a blank line, then
asset type, name, id, quantity and component rows, then data; empty fields for missing frames;
quaternion X,Y,Z,W (sign not normalised) or Euler angles in degrees; length units in the header;
time derived from the frame number and the export rate (the time column is rounded).
Bad or truncated files raise MotiveFormatError naming the line and what was expected.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

UNIT_TO_M = {"meters": 1.0, "millimeters": 1e-3, "centimeters": 1e-2}


class MotiveFormatError(ValueError):
    pass


@dataclass
class RigidBody:
    name: str
    quat_xyzw: np.ndarray   # (F, 4), NaN where missing, sign made continuous
    pos_m: np.ndarray       # (F, 3), metres, Motive axes
    missing: np.ndarray     # (F,) bool


@dataclass
class MotiveTake:
    header: dict
    rate_hz: float
    frame: np.ndarray
    t_s: np.ndarray            # frame / export rate
    bodies: dict[str, RigidBody]
    markers: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (F, 3) metres
    start_time: str = ""


def _euler_to_quat(e_deg: np.ndarray, order: str = "XYZ") -> np.ndarray:
    from scipy.spatial.transform import Rotation
    return Rotation.from_euler(order.lower(), e_deg, degrees=True).as_quat()


def read_motive_csv(path: str | Path) -> MotiveTake:
    path = Path(path)
    text = path.read_text(encoding="utf-8", errors="replace")
    rows = list(csv.reader(io.StringIO(text)))
    if len(rows) < 7:
        raise MotiveFormatError(f"{path}: {len(rows)} lines; a Motive export has a 7-line header before the data")
    kv = rows[0]
    if not kv or kv[0].strip() != "Format Version":
        raise MotiveFormatError(f"{path}:1: expected 'Format Version,...' key/value pairs, got {kv[:2]!r}")
    header = {kv[i].strip(): kv[i + 1].strip() for i in range(0, len(kv) - 1, 2)}
    version = header.get("Format Version", "")
    if version not in ("1.21", "1.22", "1.23", "1.24"):
        raise MotiveFormatError(f"{path}:1: format version {version!r}; supported: 1.21 to 1.24")
    try:
        rate = float(header.get("Export Frame Rate") or header["Capture Frame Rate"])
    except (KeyError, ValueError):
        raise MotiveFormatError(f"{path}:1: no usable 'Export Frame Rate' in the header")
    rot_type = header.get("Rotation Type", "Quaternion")
    units = header.get("Length Units", "Meters").lower()
    if units not in UNIT_TO_M:
        raise MotiveFormatError(f"{path}:1: length units {header.get('Length Units')!r}; expected Meters, Centimeters or Millimeters")
    scale = UNIT_TO_M[units]
    types, names, quantities, comps = rows[2], rows[3], rows[5], rows[6]
    if len(types) < 2 or names[1:2] != ["Name"] or comps[:1] != ["Frame"]:
        raise MotiveFormatError(f"{path}:4: expected ',Name,...' on line 4 and 'Frame,Time...' on line 7")
    ncol = len(comps)
    # Columns by (type, name, quantity, component).
    cols: dict[tuple[str, str, str], dict[str, int]] = {}
    for c in range(2, ncol):
        typ = types[c].strip() if c < len(types) else ""
        nm = names[c].strip() if c < len(names) else ""
        qty = quantities[c].strip() if c < len(quantities) else ""
        comp = comps[c].strip()
        cols.setdefault((typ, nm, qty), {})[comp] = c
    data_rows = rows[7:]
    F = len(data_rows)
    arr = np.full((F, ncol), np.nan)
    frame = np.zeros(F, dtype=np.int64)
    for i, r in enumerate(data_rows):
        line = 8 + i
        if not r:
            raise MotiveFormatError(f"{path}:{line}: empty line inside the data (truncated file?)")
        if len(r) < 2:
            raise MotiveFormatError(f"{path}:{line}: expected frame and time columns, got {len(r)} field(s)")
        try:
            frame[i] = int(r[0])
        except ValueError:
            raise MotiveFormatError(f"{path}:{line}: frame number {r[0]!r} is not an integer")
        for c in range(2, min(len(r), ncol)):
            v = r[c].strip()
            if v:
                try:
                    arr[i, c] = float(v)
                except ValueError:
                    raise MotiveFormatError(f"{path}:{line}: column {c + 1} ({comps[c]!r}) is {v!r}, not a number")
    total = header.get("Total Exported Frames")
    if total and total.isdigit() and int(total) != F:
        raise MotiveFormatError(f"{path}:{8 + F}: {F} data lines but the header says {total} exported frames (truncated?)")
    bodies = {}
    for (typ, nm, qty), comp in cols.items():
        if typ != "Rigid Body" or qty != "Rotation":
            continue
        pos = cols.get((typ, nm, "Position"), {})
        if rot_type == "Quaternion":
            try:
                q = arr[:, [comp["X"], comp["Y"], comp["Z"], comp["W"]]]
            except KeyError:
                raise MotiveFormatError(f"{path}:7: rigid body {nm!r} lacks X,Y,Z,W rotation columns")
        else:
            order = rot_type.replace(" ", "").upper()[-3:] if rot_type else "XYZ"
            e = arr[:, [comp["X"], comp["Y"], comp["Z"]]]
            q = np.full((F, 4), np.nan)
            ok = ~np.isnan(e).any(axis=1)
            q[ok] = _euler_to_quat(e[ok], order if set(order) == set("XYZ") else "XYZ")
        p = arr[:, [pos["X"], pos["Y"], pos["Z"]]] * scale if pos else np.full((F, 3), np.nan)
        miss = np.isnan(q).any(axis=1) | np.isnan(p).any(axis=1)
        bodies[nm] = RigidBody(nm, _continuous_sign(q), p, miss)
    markers = {}
    for (typ, nm, qty), comp in cols.items():
        if typ == "Marker" and qty == "Position" and {"X", "Y", "Z"} <= comp.keys():
            markers[nm] = arr[:, [comp["X"], comp["Y"], comp["Z"]]] * scale
    return MotiveTake(header, rate, frame, frame / rate, bodies, markers, header.get("Capture Start Time", ""))


def _continuous_sign(q: np.ndarray) -> np.ndarray:
    """Flips quaternion signs so consecutive valid samples have a positive dot product."""
    q = q.copy()
    n = np.linalg.norm(q, axis=1, keepdims=True)
    q = q / np.where(n > 0, n, 1)
    last = None
    for i in range(len(q)):
        if np.isnan(q[i, 0]):
            continue
        if last is not None and np.dot(q[i], last) < 0:
            q[i] = -q[i]
        last = q[i]
    return q


def _slerp(q0, q1, u):
    d = np.clip(np.dot(q0, q1), -1, 1)
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(d)
    return (np.sin((1 - u) * th) * q0 + np.sin(u * th) * q1) / np.sin(th)


@dataclass
class GapReport:
    filled: int = 0
    left_gaps: list = field(default_factory=list)  # (body, first frame, length)


def fill_gaps(take: MotiveTake, max_gap_frames: int = 10) -> GapReport:
    """SLERP rotations and cubic-spline positions across gaps up to max_gap_frames; longer gaps
    stay NaN and are reported."""
    from scipy.interpolate import CubicSpline

    rep = GapReport()
    for body in take.bodies.values():
        miss = body.missing
        if not miss.any():
            continue
        idx = np.flatnonzero(~miss)
        if len(idx) < 4:
            rep.left_gaps.append((body.name, 0, len(miss)))
            continue
        edges = np.flatnonzero(np.diff(np.r_[0, miss.astype(int), 0]))
        spline = CubicSpline(idx, body.pos_m[idx], axis=0)
        for a, b in zip(edges[::2], edges[1::2]):
            if a == 0 or b >= len(miss) or b - a > max_gap_frames:
                rep.left_gaps.append((body.name, int(a), int(b - a)))
                continue
            q0, q1 = body.quat_xyzw[a - 1], body.quat_xyzw[b]
            for k in range(a, b):
                body.quat_xyzw[k] = _slerp(q0, q1, (k - a + 1) / (b - a + 1))
            body.pos_m[a:b] = spline(np.arange(a, b))
            body.missing[a:b] = False
            rep.filled += b - a
    return rep


def planar_heading(body: RigidBody, up_axis: str = "Y") -> np.ndarray:
    """Rotation about the plane normal (Motive's up axis), unwrapped, rad. For the rig, a link
    turning counter-clockwise seen from above (world z up) turns +about Motive's +Y."""
    from scipy.spatial.transform import Rotation

    out = np.full(len(body.quat_xyzw), np.nan)
    ok = ~np.isnan(body.quat_xyzw).any(axis=1)
    r = Rotation.from_quat(body.quat_xyzw[ok])
    x_axis = r.apply([1.0, 0.0, 0.0])
    if up_axis == "Y":  # world x = Motive X, world y = -Motive Z
        ang = np.arctan2(-x_axis[:, 2], x_axis[:, 0])
    else:
        ang = np.arctan2(x_axis[:, 1], x_axis[:, 0])
    out[ok] = np.unwrap(ang)
    return out


def joint_angles(take: MotiveTake, links: list[str], base: str | None = None) -> np.ndarray:
    """(F, N) joint angles of a planar chain: q1 = heading(link1) - heading(base), qi = difference."""
    th = np.stack([planar_heading(take.bodies[n]) for n in links], axis=1)
    if base:
        th = th - planar_heading(take.bodies[base])[:, None]
    return np.diff(np.concatenate([np.zeros((len(th), 1)), th], axis=1), axis=1)


def estimate_offset(t_a: np.ndarray, rate_a: np.ndarray, t_b: np.ndarray, rate_b: np.ndarray,
                    max_offset_s: float = 2.0, step_s: float = 1e-3) -> float:
    """Clock offset d such that signal b(t) ~ a(t + d), by cross-correlating angular rates."""
    grid = np.arange(max(t_a[0], t_b[0] - max_offset_s), min(t_a[-1], t_b[-1] + max_offset_s), step_s)
    ok_b = ~np.isnan(rate_b)
    a = np.interp(grid, t_a, np.nan_to_num(rate_a))
    best, best_c = 0.0, -np.inf
    offsets = np.arange(-max_offset_s, max_offset_s, step_s)
    for coarse in (True, False):
        cand = offsets if coarse else np.arange(best - 0.02, best + 0.02, step_s / 10)
        for d in cand[:: 10 if coarse else 1]:
            b = np.interp(grid - d, t_b[ok_b], rate_b[ok_b], left=np.nan, right=np.nan)
            m = ~np.isnan(b)
            if m.sum() < 100:
                continue
            c = np.dot(a[m] - a[m].mean(), b[m] - b[m].mean()) / (np.std(a[m]) * np.std(b[m]) * m.sum() + 1e-12)
            if c > best_c:
                best, best_c = d, c
    return float(best)
