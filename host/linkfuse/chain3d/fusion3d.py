"""Fusion of a 3D chain recording: the C++ chain filter (linkfuse._core.Chain3d), VQF per segment
as the baseline, and the error measures (joint rotation, segment orientation, marker position).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .. import _core
from .rigfile import Chain, quat_to_matrix
from .sim import ChainRecording, _log


@dataclass
class ChainEstimate:
    method: str
    t_s: np.ndarray
    phis: np.ndarray          # (T, J, 3, 3) estimated joint rotations
    seconds: float = 0.0
    x: np.ndarray | None = None
    p_diag: np.ndarray | None = None
    qs_weight: np.ndarray | None = None
    counters: dict = field(default_factory=dict)
    tuning: dict = field(default_factory=dict)


def default_params(**overrides) -> dict:
    p = _core.chain3d_default_params()
    unknown = set(overrides) - set(p)
    if unknown:
        raise ValueError(f"unknown chain3d parameter(s): {sorted(unknown)}")
    p.update(overrides)
    return p


def run_filter(rec: ChainRecording, chain: Chain, params: dict | None = None, method: str = "chain3d",
               reference=None) -> ChainEstimate:
    """The firmware's 3D filter on a recording; the reference link's motion from `reference` (a
    chain3d.optitrack3d.ReferenceTrack from a Motive take) or else the simulator's truth, the
    initial pose from `chain` (q0)."""
    tr = rec.truth
    ref = reference
    R_ref, p_ref = (ref.R, ref.pos) if ref is not None else (tr.R_links[:, 0], tr.p_links[:, 0])
    w_ref, al_ref, a_ref = (ref.omega, ref.alpha, ref.accel) if ref is not None else (tr.ref_omega, tr.ref_alpha,
                                                                                      tr.ref_accel)
    f = _core.Chain3d(chain.to_core(), params or default_params())
    fresh = np.where(rec.saturated, 0, rec.fresh).astype(np.uint8)
    dt = np.diff(tr.t_s, prepend=tr.t_s[0] - (tr.t_s[1] - tr.t_s[0]))
    c = np.ascontiguousarray
    t0 = time.perf_counter()
    kw = {}
    if rec.mag_a is not None:
        fresh = fresh | np.uint8(12)
        kw = dict(mag_a=c(rec.mag_a), mag_b=c(rec.mag_b))
    out = f.run_batch(c(rec.gyro), c(rec.accel), c(fresh), c(dt), c(R_ref), c(p_ref), c(w_ref), c(al_ref), c(a_ref),
                      **kw)
    sec = time.perf_counter() - t0
    return ChainEstimate(method, tr.t_s, out["joint_R"], sec, out["x"], out["P_diag"], out["qs_weight"], f.counters(),
                         dict(params or {}))


def run_vqf(rec: ChainRecording, chain: Chain, tuning: dict | None = None, mag: bool = False) -> ChainEstimate:
    """VQF per IMU (6D, or 9D with the mount's magnetometer chip A when `mag`), each segment's orientation aligned to
    the true pose over the rest phase (the same knowledge the chain filter gets: the initial pose),
    joint rotations from neighbouring segments, the reference from the optical system."""
    from vqf import VQF

    tr = rec.truth
    tuning = dict(tuning or {})
    dt = float(tr.t_s[1] - tr.t_s[0])
    rest = tr.t_s < tr.rest_s
    L = len(chain.segments) + 1
    R_link = np.repeat(np.eye(3)[None, None], len(tr.t_s), axis=0).repeat(L, axis=1)
    R_link[:, 0] = tr.R_links[:, 0]
    seconds = 0.0
    have = set()
    for i, (link, imu) in enumerate(chain.imus):
        if link in have:
            continue  # one IMU per segment is enough for VQF
        have.add(link)
        v = VQF(dt, **tuning)
        t0 = time.perf_counter()
        if mag and rec.mag_a is not None:
            # chip A's axes are the IMU's on these mounts (rigs/*.toml: mag_rotation = the IMU's)
            out = v.updateBatch(np.ascontiguousarray(rec.gyro[:, i]), np.ascontiguousarray(rec.accel[:, i]),
                                np.ascontiguousarray(rec.mag_a[:, i]))
            q = out["quat9D"]
        else:
            out = v.updateBatch(np.ascontiguousarray(rec.gyro[:, i]), np.ascontiguousarray(rec.accel[:, i]))
            q = out["quat6D"]
        seconds += time.perf_counter() - t0
        R_sensor_world = quat_to_matrix(q) @ imu.R_link_sensor.T  # VQF frame <- link axes
        # alignment A (world <- VQF frame) from the last rest sample: A = R_true R_est^T
        k = np.flatnonzero(rest)[-1]
        A = tr.R_links[k, link] @ R_sensor_world[k].T
        R_link[:, link] = A[None] @ R_sensor_world
    phis = np.empty_like(tr.phis)
    for j, s in enumerate(chain.segments):
        phis[:, j] = np.swapaxes(R_link[:, s.parent] @ s.R_parent_joint, -1, -2) @ R_link[:, j + 1]
    return ChainEstimate("vqf9d" if mag else "vqf", tr.t_s, phis, seconds, tuning=tuning)


def joint_error_deg(est: ChainEstimate, rec: ChainRecording, t_from: float | None = None) -> np.ndarray:
    """RMS over time of the rotation angle between estimated and true joint rotations, per joint."""
    tr = rec.truth
    sel = tr.t_s >= (tr.rest_s if t_from is None else t_from)
    d = np.swapaxes(est.phis[sel], -1, -2) @ tr.phis[sel]
    ang = np.linalg.norm(_log(d), axis=-1)
    return np.degrees(np.sqrt(np.mean(ang ** 2, axis=0)))


def _angles_of(seg, R: np.ndarray) -> np.ndarray:
    """Hinge / two-axis angles of rotations R (T, 3, 3) by projecting on the axes."""
    a1 = seg.axis1
    if seg.joint == "hinge":
        v = _log(R)
        return (v @ a1)[:, None]
    # two-axis: R = Exp(q1 a1) Exp(q2 a2): a2' = R a2 = Exp(q1 a1) a2 gives q1; then the rest
    a2 = seg.axis2
    b = np.einsum("tij,j->ti", R, a2)  # = Exp(q1 a1) a2
    p = a2 - a1 * (a1 @ a2)
    q1 = np.arctan2(np.einsum("ti,i->t", b, np.cross(a1, p)), b @ p)
    from .rigfile import axis_angle

    q2 = np.empty(len(R))
    for k in range(len(R)):
        r2 = axis_angle(a1, q1[k]).T @ R[k]
        q2[k] = _log(r2[None])[0] @ a2
    return np.stack([q1, q2], axis=1)


def segment_error_deg(est: ChainEstimate, rec: ChainRecording, chain: Chain) -> np.ndarray:
    """RMS orientation error of each segment in world axes (the reference from the optical
    system), per segment."""
    tr = rec.truth
    sel = tr.t_s >= tr.rest_s
    R_est, _ = chain.forward(tr.R_links[sel, 0], tr.p_links[sel, 0], est.phis[sel])
    d = np.swapaxes(R_est[:, 1:], -1, -2) @ tr.R_links[sel, 1:]
    return np.degrees(np.sqrt(np.mean(np.linalg.norm(_log(d), axis=-1) ** 2, axis=0)))


def marker_positions(chain: Chain, R_ref, p_ref, phis) -> dict[str, np.ndarray]:
    """World positions (T, 3) of every segment marker for joint rotations phis (T, J, 3, 3)."""
    R, p = chain.forward(R_ref, p_ref, phis)
    out = {}
    for name, v in chain.reference_markers.items():
        out[name] = p[:, 0] + np.einsum("tij,j->ti", R[:, 0], v)
    for j, s in enumerate(chain.segments):
        for name, v in s.markers.items():
            out[name] = p[:, j + 1] + np.einsum("tij,j->ti", R[:, j + 1], v)
    return out


def marker_error_cm(est: ChainEstimate, rec: ChainRecording, chain: Chain) -> dict[str, float]:
    """RMS position error of each segment marker (cm) and their worst instant over all."""
    tr = rec.truth
    sel = tr.t_s >= tr.rest_s
    m_est = marker_positions(chain, tr.R_links[sel, 0], tr.p_links[sel, 0], est.phis[sel])
    m_true = marker_positions(chain, tr.R_links[sel, 0], tr.p_links[sel, 0], tr.phis[sel])
    out = {}
    worst = 0.0
    for name in m_est:
        if name in chain.reference_markers:
            continue
        e = np.linalg.norm(m_est[name] - m_true[name], axis=1)
        out[name] = float(100 * np.sqrt(np.mean(e ** 2)))
        worst = max(worst, float(100 * e.max()))
    out["max"] = worst
    return out
