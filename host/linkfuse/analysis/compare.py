"""`linkfuse compare SESSION TAKE.csv`: the node's fused joint angles against OptiTrack.

Steps: read the session's STATE and RAW tables and the Motive take; fill short gaps (SLERP);
joint angles of the planar chain from the rigid bodies (relative rotation about the plane
normal); the clock offset by cross-correlating link 1's angular rate (gyro vs Motive); the frame
alignment as the constant angle difference over the rest before the motion; then RMSE and maximum
error over the motion window, and a report folder: PNG figures, the aligned series as CSV, and a
Markdown summary.
"""

from __future__ import annotations

import csv
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..capture.session import load_table
from .optitrack import estimate_offset, fill_gaps, joint_angles, planar_heading, read_motive_csv


@dataclass
class Comparison:
    rmse_deg: np.ndarray
    max_err_deg: np.ndarray
    clock_offset_s: float
    frame_offset_deg: np.ndarray
    window_s: tuple[float, float]
    gaps_filled: int
    gaps_left: list
    report_dir: Path


def compare(session: str | Path, take_csv: str | Path, out_dir: str | Path | None = None,
            links: tuple[str, ...] = ("Link1", "Link2"), base: str | None = "Platform", max_gap_frames: int = 12,
            progress=lambda m: print(m, file=sys.stderr)) -> Comparison:
    session = Path(session)
    out = Path(out_dir) if out_dir else session / "report"
    out.mkdir(parents=True, exist_ok=True)
    st = load_table(session, "state")
    raw = load_table(session, "raw_samples")
    n = len(links)
    if len(st.get("seq", [])) == 0:
        raise SystemExit(f"compare: {session} has no STATE samples (was the fusion node streaming?)")
    progress(f"[compare] session: {len(st['seq']):,} fused states, {len(raw['seq']):,} raw samples")
    take = read_motive_csv(take_csv)
    gaps = fill_gaps(take, max_gap_frames)
    progress(f"[compare] take: {len(take.frame):,} frames at {take.rate_hz:g} Hz, {len(take.bodies)} rigid bodies; "
             f"{gaps.filled} missing frames filled, {len(gaps.left_gaps)} longer gaps left")
    for name in (*links, *( [base] if base else [])):
        if name not in take.bodies:
            raise SystemExit(f"compare: rigid body {name!r} not in {take_csv} (has {sorted(take.bodies)})")
    q_mo = joint_angles(take, list(links), base)
    t_mo = take.t_s
    # IMU clock: STATE time_us (the master time base); order by time
    t_st = st["time_us"] * 1e-6
    order = np.argsort(t_st)
    t_st = t_st[order]
    q_st = np.stack([st[f"angle_{j}"][order] for j in range(n)], axis=1)
    qd_st = np.stack([st[f"rate_{j}"][order] for j in range(n)], axis=1)
    # Clock offset from link 1's absolute rate: gyro z of node 1 vs Motive heading rate.
    sel = raw["node"] == 1
    t_g = raw["sample_time_us"][sel] * 1e-6
    g = raw["gyro_z"][sel]
    h1 = planar_heading(take.bodies[links[0]]) - (planar_heading(take.bodies[base]) if base else 0)
    rate_mo = np.gradient(h1, t_mo)
    offset = estimate_offset(t_g, g, t_mo, rate_mo)
    progress(f"[compare] clock offset (OptiTrack -> IMU time): {offset * 1e3:+.1f} ms")
    q_ref = np.stack([np.interp(t_st, t_mo + offset, q_mo[:, j], left=np.nan, right=np.nan) for j in range(n)], axis=1)
    # Motion window: from 0.2 s before the first joint rate above 0.5 rad/s to the end of the overlap.
    moving = np.flatnonzero(np.max(np.abs(qd_st), axis=1) > 0.5)
    t0 = t_st[moving[0]] - 0.2 if len(moving) else t_st[0]
    rest = (t_st < t0 - 0.05) & ~np.isnan(q_ref).any(axis=1)
    frame_off = np.nanmean(q_st[rest] - q_ref[rest], axis=0) if rest.sum() > 10 else np.zeros(n)
    q_ref_aligned = q_ref + frame_off
    win = (t_st >= t0) & ~np.isnan(q_ref).any(axis=1)
    err = np.degrees(q_st[win] - q_ref_aligned[win])
    rmse = np.sqrt(np.mean(err ** 2, axis=0))
    mx = np.max(np.abs(err), axis=0)
    # Report.
    with open(out / "aligned.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s"] + [f"q{j + 1}_est_rad" for j in range(n)] + [f"q{j + 1}_optitrack_rad" for j in range(n)])
        for k in np.flatnonzero(~np.isnan(q_ref).any(axis=1)):
            w.writerow([f"{t_st[k]:.6f}"] + [f"{v:.6f}" for v in q_st[k]] + [f"{v:.6f}" for v in q_ref_aligned[k]])
    _figures(out, t_st, q_st, q_ref_aligned, qd_st, t_g, g, win, n)
    lines = ["# linkfuse comparison", "", f"- session: `{session}`", f"- OptiTrack take: `{take_csv}`",
             f"- clock offset (OptiTrack to IMU time): {offset * 1e3:+.1f} ms",
             "- frame alignment (rest before the motion): " + ", ".join(f"q{j + 1} {np.degrees(v):+.2f} deg" for j, v in enumerate(frame_off)),
             f"- motion window: {t0:.2f} s to {t_st[win][-1]:.2f} s",
             f"- OptiTrack gaps filled: {gaps.filled} frames; left as gaps: {gaps.left_gaps or 'none'}", "",
             "| joint | RMSE (deg) | max error (deg) |", "|---|---:|---:|"]
    lines += [f"| q{j + 1} | {rmse[j]:.2f} | {mx[j]:.2f} |" for j in range(n)]
    lines += ["", "Figures: `angles.png`, `error.png`, `rates.png`; aligned series: `aligned.csv`."]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    return Comparison(rmse, mx, offset, np.degrees(frame_off), (float(t0), float(t_st[win][-1])), gaps.filled,
                      gaps.left_gaps, out)


def _figures(out, t, q, q_ref, qd, t_g, g, win, n):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(n, 1, figsize=(9, 2.6 * n), sharex=True)
    for j in range(n):
        ax[j].plot(t, np.degrees(q_ref[:, j]), "b--", lw=2, label="OptiTrack")
        ax[j].plot(t, np.degrees(q[:, j]), "r", lw=1, label="fused on the node (STATE)")
        ax[j].set_ylabel(f"q{j + 1} (deg)")
    ax[0].legend(fontsize=8)
    ax[-1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(out / "angles.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(9, 3))
    for j in range(n):
        e = np.where(win, np.degrees(q[:, j] - q_ref[:, j]), np.nan)
        ax.plot(t, e, lw=1, label=f"q{j + 1}")
    ax.set_ylabel("error (deg)")
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "error.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(9, 3))
    ax.plot(t_g, g, color="0.6", lw=0.8, label="gyro z, link 1")
    ax.plot(t, qd[:, 0], "r", lw=1, label="fused dq1/dt")
    ax.set_ylabel("rad/s")
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "rates.png", dpi=110)
    plt.close(fig)
