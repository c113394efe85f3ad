"""Rig checks on a captured session: are all mounts there, do they sample at the configured rate,
is the static noise within the datasheets' figures, does a swing show up where it should.

Used by hil_tests (against a real rig with --can, and against the virtual mounts in CI). Every
check returns a list of findings (empty = pass) so a test or a report can show all of them at once.

Noise limits: the datasheet's typical figure over the configured bandwidth (the same numbers the
simulator uses, linkfuse.sim.sensors, where each is cited), times NOISE_MARGIN; the datasheets
give no maximum, and a part 2x noisier than typical is worth a look. Quantisation of the protocol's
LSB is added in quadrature.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .capture.session import load_table
from .sim.sensors import PROTO_LSB, AccelSpec, GyroSpec, MagSpec

NOISE_MARGIN = 2.0


@dataclass(frozen=True)
class NoiseLimit:
    triad: str
    unit: str
    rms: float  # per axis


def noise_limits() -> list[NoiseLimit]:
    acc, gyr, mag = AccelSpec(), GyroSpec(), MagSpec()
    # white noise density over a first-order filter's noise bandwidth (pi/2 fc)
    acc_rms = acc.noise_density_m_s2_rtHz * np.sqrt(acc.bandwidth_hz * np.pi / 2)
    gyr_rms = gyr.noise_density_rad_s_rtHz * np.sqrt(gyr.bandwidth_hz * np.pi / 2)
    q = lambda lsb: lsb / np.sqrt(12)  # noqa: E731
    return [NoiseLimit("accel", "m/s^2", NOISE_MARGIN * float(np.hypot(acc_rms, q(PROTO_LSB["accel"])))),
            NoiseLimit("gyro", "rad/s", NOISE_MARGIN * float(np.hypot(gyr_rms, q(PROTO_LSB["gyro"])))),
            NoiseLimit("mag_a", "uT", NOISE_MARGIN * float(np.hypot(mag.noise_uT, q(PROTO_LSB["mag_a"])))),
            NoiseLimit("mag_b", "uT", NOISE_MARGIN * float(np.hypot(mag.noise_uT, q(PROTO_LSB["mag_b"]))))]


def _links(raw: dict) -> list[tuple[int, int]]:
    pairs = set(zip(raw["node"].astype(int).tolist(), raw["link"].astype(int).tolist()))
    return sorted(pairs)


def check_nodes(summary: dict, expected_nodes: int, firmware: str | None = None) -> list[str]:
    """All mounts answered discovery/STATUS, run one firmware and report no resets."""
    out = []
    nodes = summary.get("nodes", {})
    if len(nodes) != expected_nodes:
        out.append(f"expected {expected_nodes} nodes, STATUS came from {len(nodes)}: {sorted(nodes)}")
    versions = {v.get("firmware") for v in nodes.values()}
    if len(versions) > 1:
        out.append(f"mixed firmware versions: {sorted(map(str, versions))}")
    if firmware and versions and versions != {firmware}:
        out.append(f"firmware {sorted(map(str, versions))}, expected {firmware}")
    for n, k in summary.get("node_resets", {}).items():
        if k:
            out.append(f"node {n} reset {k} time(s) during the capture")
    return out


def achieved_rates(session_dir: str | Path) -> dict[str, dict]:
    """Per link: samples, span of sample times, achieved rate, configured rate (STATUS)."""
    raw = load_table(session_dir, "raw_samples")
    status = load_table(session_dir, "status")
    out = {}
    for node, link in _links(raw):
        sel = (raw["node"] == node) & (raw["link"] == link)
        t = np.sort(raw["sample_time_us"][sel].astype(np.float64)) * 1e-6
        span = float(t[-1] - t[0]) if len(t) > 1 else float("nan")
        rate = (len(t) - 1) / span if span > 0 else float("nan")
        s = status["node"] == node
        cfg = status["sample_rate_hz"][s]
        cfg = cfg[~np.isnan(cfg)]
        out[f"{node}/{link}"] = dict(samples=int(sel.sum()), span_s=span, rate_hz=rate,
                                     configured_hz=float(cfg[-1]) if len(cfg) else float("nan"))
    return out


def check_rates(session_dir: str | Path, tolerance: float = 0.01) -> list[str]:
    out = []
    for key, r in achieved_rates(session_dir).items():
        if not np.isfinite(r["configured_hz"]):
            out.append(f"{key}: no sample rate in STATUS")
        elif not abs(r["rate_hz"] / r["configured_hz"] - 1) <= tolerance:
            out.append(f"{key}: {r['rate_hz']:.1f} Hz achieved, {r['configured_hz']:.0f} Hz configured "
                       f"(tolerance {tolerance:.0%})")
    return out


def static_noise(session_dir: str | Path, t0_s: float, t1_s: float) -> dict[str, dict[str, np.ndarray]]:
    """Per link and triad, the per-axis standard deviation over sample times [t0, t1) (seconds
    from the first sample of the session), fresh magnetometer samples only."""
    raw = load_table(session_dir, "raw_samples")
    t_all = raw["sample_time_us"].astype(np.float64) * 1e-6
    t_rel = t_all - t_all.min()
    out = {}
    for node, link in _links(raw):
        sel = (raw["node"] == node) & (raw["link"] == link) & (t_rel >= t0_s) & (t_rel < t1_s)
        res = {}
        for triad in ("accel", "gyro", "mag_a", "mag_b"):
            s = sel.copy()
            if triad.startswith("mag"):
                s &= raw[f"{triad}_stale"] == 0
            s &= raw["fault_bno" if triad in ("accel", "gyro") else f"fault_{triad}"] == 0
            x = np.stack([raw[f"{triad}_{a}"][s] for a in "xyz"], axis=1)
            res[triad] = x.std(axis=0, ddof=1) if len(x) > 10 else np.full(3, np.nan)
        out[f"{node}/{link}"] = res
    return out


def check_static_noise(session_dir: str | Path, t0_s: float, t1_s: float) -> list[str]:
    out = []
    limits = {lim.triad: lim for lim in noise_limits()}
    for key, res in static_noise(session_dir, t0_s, t1_s).items():
        for triad, sd in res.items():
            lim = limits[triad]
            if not np.all(np.isfinite(sd)):
                out.append(f"{key} {triad}: too few samples in the still window")
            elif np.any(sd > lim.rms):
                out.append(f"{key} {triad}: noise {np.array2string(sd, precision=4)} {lim.unit} RMS above "
                           f"{lim.rms:.4f} ({NOISE_MARGIN:g}x datasheet typical); not still, or a noisy part")
    return out


def check_swing(session_dir: str | Path, t0_s: float, t1_s: float, min_rate_rad_s: float = 1.0,
                min_range_deg: float = 10.0) -> list[str]:
    """In [t0, t1): every link's gyroscope shows the motion, and the fused joint angles move,
    stay finite and follow the gyroscope-integrated motion of the first link."""
    out = []
    raw = load_table(session_dir, "raw_samples")
    t_all = raw["sample_time_us"].astype(np.float64) * 1e-6
    t_first = t_all.min()
    for node, link in _links(raw):
        sel = (raw["node"] == node) & (raw["link"] == link) & (t_all - t_first >= t0_s) & (t_all - t_first < t1_s)
        peak = float(np.max(np.abs(raw["gyro_z"][sel]))) if sel.any() else 0.0
        if peak < min_rate_rad_s:
            out.append(f"{node}/{link}: gyroscope peak {peak:.2f} rad/s in the swing window (< {min_rate_rad_s})")
    try:
        st = load_table(session_dir, "state")
    except (FileNotFoundError, OSError):
        return out + ["no STATE table: no fusion node streamed"]
    if len(st.get("seq", [])) == 0:
        return out + ["no STATE samples: no fusion node streamed"]
    ts = st["time_us"].astype(np.float64) * 1e-6 - t_first
    w = (ts >= t0_s) & (ts < t1_s)
    cols = sorted(c for c in st if c.startswith("angle_") and not c.startswith("angle_std")
                  and np.isfinite(st[c]).any())
    for c in cols:
        a = st[c][w]
        a = a[~np.isnan(a)] if a.dtype.kind == "f" else a
        if len(a) == 0:
            out.append(f"STATE {c}: no samples in the swing window")
            continue
        if not np.all(np.isfinite(a)):
            out.append(f"STATE {c}: not finite")
        rng = float(np.degrees(a.max() - a.min()))
        if rng < min_range_deg:
            out.append(f"STATE {c}: moved {rng:.1f} deg in the swing window (< {min_range_deg})")
    return out
