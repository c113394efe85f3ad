"""Calibration from recorded sessions: magnetometer ellipsoid fit (hard + soft iron) per sensor,
gyroscope bias from a rest phase, and a report of the fit quality.

Ellipsoid model (thesis eq. 3.6): z = C (m + b) + v  <=>  m = A (z - o) with |m| = const.
The fit is the algebraic least-squares quadric a x^2 + b y^2 + c z^2 + 2 d xy + 2 e xz + 2 f yz +
2 g x + 2 h y + 2 i z = 1 (9 unknowns); its centre is the offset o, and the symmetric square root of
its shape matrix, scaled to the mean field magnitude, is A. It needs rotations that cover the
sphere (or, for a planar rig, the circle): the coverage is reported and a fit from poor coverage
is flagged.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from ..capture.session import load_table


def fit_ellipsoid(z: np.ndarray) -> dict:
    z = np.asarray(z, dtype=float)
    z = z[np.all(np.isfinite(z), axis=1)]
    if len(z) < 20:
        raise ValueError(f"{len(z)} samples: an ellipsoid fit needs at least 20")
    x, y, w = z[:, 0], z[:, 1], z[:, 2]
    D = np.column_stack([x * x, y * y, w * w, 2 * x * y, 2 * x * w, 2 * y * w, 2 * x, 2 * y, 2 * w])
    sol, *_ = np.linalg.lstsq(D, np.ones(len(z)), rcond=None)
    a, b, c, d, e, f, g, h, i = sol
    Q = np.array([[a, d, e], [d, b, f], [e, f, c]])
    v = np.array([g, h, i])
    offset = -np.linalg.solve(Q, v)
    k = 1 + offset @ Q @ offset
    M = Q / k
    evals, evecs = np.linalg.eigh(M)
    if np.any(evals <= 0):
        raise ValueError("the samples do not determine an ellipsoid (too little rotation coverage?)")
    A = evecs @ np.diag(np.sqrt(evals)) @ evecs.T  # |A (z - o)| = 1
    u = (z - offset) @ A.T
    radius = float(np.mean(np.linalg.norm((z - offset), axis=1)))
    A *= radius  # keep the physical scale: calibrated readings in uT
    m = (z - offset) @ A.T
    norms = np.linalg.norm(m, axis=1)
    dirs = u / np.linalg.norm(u, axis=1, keepdims=True)
    # coverage: share of 26 directions (cube faces, edges, corners) with a sample within 30 deg
    grid = np.array([[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)], float)
    grid /= np.linalg.norm(grid, axis=1, keepdims=True)
    coverage = float(np.mean(np.max(dirs @ grid.T, axis=0) > np.cos(np.radians(30))))
    return dict(offset_uT=offset.tolist(), matrix=A.tolist(), field_uT=float(np.mean(norms)),
                residual_rms_uT=float(np.std(norms)), coverage=coverage, samples=int(len(z)))


def fit_circle(z2: np.ndarray) -> dict:
    """Planar rig: 2D hard/soft-iron fit of the in-plane components (an ellipse)."""
    z2 = np.asarray(z2, dtype=float)
    z2 = z2[np.all(np.isfinite(z2), axis=1)]
    x, y = z2[:, 0], z2[:, 1]
    D = np.column_stack([x * x, y * y, 2 * x * y, 2 * x, 2 * y])
    sol, *_ = np.linalg.lstsq(D, np.ones(len(z2)), rcond=None)
    a, b, d, g, h = sol
    Q = np.array([[a, d], [d, b]])
    o = -np.linalg.solve(Q, np.array([g, h]))
    M = Q / (1 + o @ Q @ o)
    ev, V = np.linalg.eigh(M)
    if np.any(ev <= 0):
        raise ValueError("the samples do not determine an ellipse")
    A = V @ np.diag(np.sqrt(ev)) @ V.T
    r = float(np.mean(np.linalg.norm(z2 - o, axis=1)))
    A *= r
    ang = np.arctan2(*(z2 - o).T[::-1])
    span = float(np.ptp(np.unwrap(np.sort(ang)))) if len(ang) else 0.0
    norms = np.linalg.norm((z2 - o) @ A.T, axis=1)
    return dict(offset_uT=o.tolist(), matrix=A.tolist(), residual_rms_uT=float(np.std(norms)),
                arc_deg=float(np.degrees(span)), samples=int(len(z2)))


def rest_mask(gyro: np.ndarray, accel: np.ndarray, rate_thr: float = 0.05, window: int = 100,
              accel_sd_thr: float = 0.2) -> np.ndarray:
    """Samples in a rest phase: |gyro| below rate_thr (rad/s) and the specific force steady over a
    window (standard deviation below accel_sd_thr, m/s^2: 3x the BNO055's per-sample noise)."""
    w = np.linalg.norm(gyro, axis=1) < rate_thr
    a = np.linalg.norm(accel, axis=1)
    k = np.ones(window) / window
    mean = np.convolve(a, k, mode="same")
    var = np.convolve(a * a, k, mode="same") - mean ** 2
    return w & (var < accel_sd_thr ** 2)


def calibrate_session(session: str | Path) -> dict:
    raw = load_table(session, "raw_samples")
    out = {"links": []}
    for node in sorted(set(raw["node"].tolist())):
        sel = raw["node"] == node
        g = np.stack([raw[f"gyro_{a}"][sel] for a in "xyz"], axis=1)
        acc = np.stack([raw[f"accel_{a}"][sel] for a in "xyz"], axis=1)
        rest = rest_mask(g, acc)
        entry = {"node": int(node), "rest_samples": int(rest.sum())}
        if rest.sum() >= 100:
            entry["gyro_bias_rad_s"] = np.mean(g[rest], axis=0).tolist()
            entry["gyro_bias_sigma_rad_s"] = (np.std(g[rest], axis=0) / np.sqrt(rest.sum())).tolist()
        for name in ("mag_a", "mag_b"):
            fresh = raw[f"{name}_stale"][sel] == 0
            z = np.stack([raw[f"{name}_{a}"][sel][fresh] for a in "xyz"], axis=1)
            try:
                entry[name] = fit_ellipsoid(z)
            except (ValueError, np.linalg.LinAlgError) as exc:
                try:
                    entry[name] = fit_circle(z[:, :2]) | {"note": f"3D fit impossible ({exc}); in-plane fit only"}
                except (ValueError, np.linalg.LinAlgError) as exc2:
                    entry[name] = {"error": str(exc2)}
        out["links"].append(entry)
    return out


def main(session: str, out: str | None = None) -> int:
    res = calibrate_session(session)
    for e in res["links"]:
        line = f"node {e['node']}: rest {e['rest_samples']} samples"
        if "gyro_bias_rad_s" in e:
            line += ", gyro bias [" + ", ".join(f"{np.degrees(v):+.3f}" for v in e["gyro_bias_rad_s"]) + "] deg/s"
        print(line)
        for name in ("mag_a", "mag_b"):
            f = e.get(name, {})
            if "error" in f:
                print(f"  {name}: no fit ({f['error']})")
                continue
            cov = f.get("coverage")
            quality = f"coverage {cov:.0%}" if cov is not None else f"arc {f.get('arc_deg', 0):.0f} deg"
            warn = "  POOR COVERAGE: rotate the sensor through all orientations" if (cov is not None and cov < 0.6) or \
                   (cov is None and f.get("arc_deg", 0) < 270) else ""
            print(f"  {name}: offset [" + ", ".join(f"{v:.2f}" for v in f["offset_uT"]) + f"] uT, residual "
                  f"{f['residual_rms_uT']:.2f} uT, {quality}{warn}")
    if out:
        p = Path(out)
        rig = json.loads(p.read_text()) if p.exists() else {}
        rig["calibration"] = [{k: {kk: e[k][kk] for kk in ("offset_uT", "matrix")} for k in ("mag_a", "mag_b")
                               if k in e and "offset_uT" in e[k] and len(e[k]["offset_uT"]) == 3} for e in res["links"]]
        rig["gyro_bias_rad_s"] = [e.get("gyro_bias_rad_s") for e in res["links"]]
        rig["calibration_report"] = res
        p.write_text(json.dumps(rig, indent=2))
        print(f"wrote {p}", file=sys.stderr)
    return 0
