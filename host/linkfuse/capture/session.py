"""A capture session folder: the raw frames as received, and the tables decoded from them.

    SESSION/raw.log              candump log, appended and flushed at least every 100 ms
    SESSION/manifest.json        rig configuration, nodes (firmware, config hash), bus settings,
                                 start time, host version, loss counts
    SESSION/raw_samples.parquet  per-link RAW samples, reassembled, in order
    SESSION/state.parquet        fused STATE samples
    SESSION/status.parquet       STATUS pages
    SESSION/events.parquet       node resets, error frames, unknown ids, losses

`build_tables` (also `linkfuse session rebuild DIR`) rebuilds everything but the capture settings
from raw.log alone, so a session killed mid-run is still readable.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import __version__
from ..protocol import BatchDecoder, Frames, reassemble_raw, reassemble_state
from .candump import read_log

RAW_LOG = "raw.log"
MANIFEST = "manifest.json"


def _table(cols: dict[str, np.ndarray]) -> pa.Table:
    return pa.table({k: np.asarray(v) for k, v in cols.items()})


def status_table(frames: Frames, decoder: BatchDecoder) -> dict[str, np.ndarray]:
    pages = decoder.decode_mux(frames, "STATUS")
    n_total = sum(len(p["row"]) for p in pages.values())
    names = sorted({k for p in pages.values() for k in p if k not in ("row",)})
    out = {k: np.full(n_total, np.nan) for k in names}
    i = 0
    for v, p in pages.items():
        m = len(p["row"])
        for k in names:
            if k in p:
                out[k][i:i + m] = p[k]
        i += m
    order = np.argsort(out["t"], kind="stable") if n_total else np.zeros(0, int)
    return {k: v[order] for k, v in out.items()}


def node_resets(status: dict[str, np.ndarray]) -> dict[int, np.ndarray]:
    """Times at which a node's uptime went backwards (it restarted), per node."""
    out = {}
    if len(status.get("t", [])) == 0:
        return out
    sel = ~np.isnan(status["uptime_ms"])
    for node in np.unique(status["node"][sel]).astype(int):
        s = sel & (status["node"] == node)
        up, t = status["uptime_ms"][s], status["t"][s]
        back = np.flatnonzero(np.diff(up) < 0) + 1
        if len(back):
            out[node] = t[back]
    return out


def nodes_from_status(status: dict[str, np.ndarray]) -> dict[int, dict]:
    """The last reported identity of every node seen."""
    nodes: dict[int, dict] = {}
    if len(status.get("t", [])) == 0:
        return nodes
    for node in np.unique(status["node"]).astype(int):
        s = status["node"] == node
        info: dict = {}
        for key in ("fw_major", "fw_minor", "fw_patch", "config_hash", "mode", "link_mask", "n_joints", "role",
                    "sample_rate_hz", "samples_dropped", "i2c_errors", "spi_errors", "bus_off_count", "reset_cause",
                    "uptime_ms"):
            v = status[key][s]
            v = v[~np.isnan(v)]
            if len(v):
                info[key] = int(v[-1])
        if {"fw_major", "fw_minor", "fw_patch"} <= info.keys():
            info["firmware"] = f"{info['fw_major']}.{info['fw_minor']}.{info['fw_patch']}"
        if "config_hash" in info:
            info["config_hash_hex"] = f"0x{info['config_hash']:08x}"
        rest = _rest_from_status(status, s)
        if rest:
            info["rest"] = rest
        nodes[node] = info
    return nodes


REST_STATES = ("none", "collecting", "applied", "too short")  # the DBC's STATUS rest_state values


def _rest_from_status(status: dict[str, np.ndarray], sel: np.ndarray) -> dict | None:
    """The fusion node's last rest-phase report (STATUS pages 5-6): state, samples averaged, and
    per chain link the gyro z bias (rad/s) and in-plane accelerometer offsets (m/s^2, link
    frame) it applied. None for a node that reports no rest phase."""
    def last(key):
        v = status.get(key)
        if v is None:
            return None
        v = v[sel]
        v = v[~np.isnan(v)]
        return float(v[-1]) if len(v) else None

    state = last("rest_state")
    if state is None or int(state) == 0:
        return None
    out = {"state": REST_STATES[int(state)] if int(state) < len(REST_STATES) else int(state),
           "samples": int(last("rest_samples") or 0)}
    if int(state) == 2:
        out["gyro_bias_rad_s"] = [last(f"rest_gyro_bias_{j}") for j in range(2)]
        out["accel_offset_m_s2"] = [[last(f"rest_accel_x_{j}"), last(f"rest_accel_y_{j}")] for j in range(2)]
    return out


def build_tables(session_dir: str | Path, decoder: BatchDecoder | None = None, progress=None) -> dict:
    """Decodes raw.log into the session's tables and returns the loss summary."""
    d = Path(session_dir)
    decoder = decoder or BatchDecoder()
    t0 = time.perf_counter()
    frames = read_log(d / RAW_LOG)
    if progress:
        progress(f"read {len(frames):,} frames from {RAW_LOG}")
    status = status_table(frames, decoder)
    resets = node_resets(status)
    raw = reassemble_raw(frames, decoder, reset_times=resets)
    state = reassemble_state(frames, decoder)
    msg, _, _ = decoder.classify(frames)
    unknown = int(((msg < 0) & ~frames.error).sum())
    errors = int(frames.error.sum())
    events = {"t": [], "kind": [], "node": [], "link": [], "count": []}
    for node, times in resets.items():
        for t in times:
            events["t"].append(float(t)); events["kind"].append("node_reset"); events["node"].append(node)
            events["link"].append(-1); events["count"].append(1)
    for t in frames.t[frames.error]:
        events["t"].append(float(t)); events["kind"].append("error_frame"); events["node"].append(-1)
        events["link"].append(-1); events["count"].append(1)
    loss = {}
    for (node, link), st in raw.stats.items():
        loss[f"{node}/{link}"] = asdict(st)
        for kind in ("lost", "duplicates", "incomplete", "late"):
            if getattr(st, kind):
                events["t"].append(float("nan")); events["kind"].append(kind); events["node"].append(node)
                events["link"].append(link); events["count"].append(getattr(st, kind))
    if unknown:
        events["t"].append(float("nan")); events["kind"].append("unknown_id"); events["node"].append(-1)
        events["link"].append(-1); events["count"].append(unknown)
    # A node that stopped streaming before the end (killed, unplugged, reset for good), and
    # samples whose sensors reported a fault.
    # Silence is judged on the stream's own clock (sample times): a node whose last sample is
    # more than 0.2 s older than the newest sample of any node stopped early.
    silent, faults = {}, {}
    if len(raw.samples["seq"]) and len(frames):
        ts = raw.samples["sample_time_us"].astype(np.float64) * 1e-6
        t_end = float(ts.max())
        for node in np.unique(raw.samples["node"]).astype(int):
            sel = raw.samples["node"] == node
            last = float(ts[sel].max())
            if t_end - last > 0.2:
                silent[str(node)] = round(t_end - last, 3)
                events["t"].append(float(np.nanmax(raw.samples["t_rx"][sel]))); events["kind"].append("node_silent")
                events["node"].append(node); events["link"].append(-1); events["count"].append(1)
            for link in np.unique(raw.samples["link"][sel]).astype(int):
                s2 = sel & (raw.samples["link"] == link)
                bad = (raw.samples["fault_bno"][s2] + raw.samples["fault_mag_a"][s2] + raw.samples["fault_mag_b"][s2]) > 0
                if bad.any():
                    faults[f"{node}/{link}"] = int(bad.sum())
                    events["t"].append(float(raw.samples["t_rx"][s2][bad][0])); events["kind"].append("sensor_fault")
                    events["node"].append(node); events["link"].append(link); events["count"].append(int(bad.sum()))
    pq.write_table(_table(raw.samples), d / "raw_samples.parquet", compression="none")
    pq.write_table(_table(state), d / "state.parquet", compression="lz4")
    pq.write_table(_table(status), d / "status.parquet")
    pq.write_table(pa.table({k: np.asarray(v) for k, v in events.items()}), d / "events.parquet")
    summary = dict(frames=len(frames), unknown_id_frames=unknown, error_frames=errors,
                   raw_samples=int(len(raw.samples["seq"])), state_samples=int(len(state["seq"])),
                   node_resets={str(k): len(v) for k, v in resets.items()}, loss=loss,
                   silent_nodes_s=silent, sensor_fault_samples=faults,
                   nodes={str(k): v for k, v in nodes_from_status(status).items()},
                   build_seconds=round(time.perf_counter() - t0, 3))
    manifest_path = d / MANIFEST
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    manifest.setdefault("host_version", __version__)
    manifest["tables"] = summary
    manifest_path.write_text(json.dumps(manifest, indent=2, default=str))
    return summary


def write_manifest(session_dir: Path, **fields) -> None:
    path = Path(session_dir) / MANIFEST
    m = json.loads(path.read_text()) if path.exists() else {}
    m.update(fields)
    m.setdefault("host_version", __version__)
    path.write_text(json.dumps(m, indent=2, default=str))


def load_table(session_dir: str | Path, name: str) -> dict[str, np.ndarray]:
    t = pq.read_table(Path(session_dir) / f"{name}.parquet")
    return {c: t.column(c).to_numpy() for c in t.column_names}
