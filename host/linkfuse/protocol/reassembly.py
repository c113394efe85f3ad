"""Reassembly of the sample stream: per node and link, complete samples in sequence order.

Both paths follow the same rules:
- The sequence counter (16 bits on CAN FD RAW, 12 bits on classic fragments) is unwrapped per
  (node, link) relative to the highest value seen.
- A repeat of an already seen sample is a duplicate: counted, dropped.
- A sample older than the newest by at most `window` is a reordering: put back in order.
- A backward jump beyond the window, or a node reset reported by STATUS, starts a new epoch
  (the counter restarted): counted as a reset; the epochs are kept apart, in arrival order.
- Gaps in the unwrapped counter are losses; classic samples with a missing fragment are losses
  (`incomplete`). Nothing is dropped silently, and a loss never blocks later samples.

`reassemble_raw` (and `reassemble_state`) work on a whole recording with numpy;
`StreamReassembler` does the same frame by frame for live capture. Tests prove they agree.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .batch import BatchDecoder, Frames

TRIADS = ("accel", "gyro", "mag_bno", "mag_a", "mag_b", "highg")
FLAGS = ("accel_saturated", "gyro_saturated", "mag_bno_stale", "mag_a_stale", "mag_b_stale", "mag_a_saturated",
         "mag_b_saturated", "fault_bno", "fault_mag_a", "fault_mag_b", "time_unsynced", "highg_present",
         "highg_saturated")
RAW_COLUMNS = ("sample_time_us",) + FLAGS + tuple(f"{t}_{a}" for t in TRIADS for a in "xyz")
DEFAULT_WINDOW = 64


@dataclass
class LinkStats:
    frames: int = 0
    samples: int = 0
    duplicates: int = 0
    lost: int = 0
    incomplete: int = 0
    reordered: int = 0
    late: int = 0
    resets: int = 0

    def add(self, other: LinkStats) -> None:
        for k in self.__dataclass_fields__:
            setattr(self, k, getattr(self, k) + getattr(other, k))


@dataclass
class Reassembled:
    samples: dict[str, np.ndarray]
    stats: dict[tuple[int, int], LinkStats] = field(default_factory=dict)

    def total(self) -> LinkStats:
        t = LinkStats()
        for s in self.stats.values():
            t.add(s)
        return t


def _wrap(d: np.ndarray, modulus: int) -> np.ndarray:
    half = modulus // 2
    return (d + half) % modulus - half


def _epochs(key: np.ndarray, seq: np.ndarray, t: np.ndarray, node: np.ndarray, modulus: int, window: int,
            reset_times: dict[int, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For frames sorted by (key, arrival): epoch id, unwrapped counter, and a reset mask.

    The counter is unwrapped against the highest value seen so far in the epoch (as the
    streaming path does), so a reordered sample does not shift the ones after it."""
    n = len(seq)
    if n == 0:
        z = np.zeros(0, np.int64)
        return z, z, np.zeros(0, bool)
    start = np.ones(n, dtype=bool)
    start[1:] = key[1:] != key[:-1]
    reset = np.zeros(n, dtype=bool)
    if reset_times:
        # A STATUS report of a restart arrives after the restart itself: mark the last backward
        # step of the counter within the second before the report; failing that, the first frame
        # after it.
        d_all = np.zeros(n, dtype=np.int64)
        d_all[1:] = _wrap(seq[1:] - seq[:-1], modulus)
        for nd, times in reset_times.items():
            sel = np.flatnonzero((node == nd) & ~start)
            if len(sel) < 1:
                continue
            times = np.sort(np.asarray(times, dtype=float))
            back = sel[d_all[sel] < 0]
            tb = t[back]
            j = np.searchsorted(tb, times, side="right") - 1  # last backward step at or before each report
            has = (j >= 0) & (tb[np.maximum(j, 0)] > times - 1.0) if len(back) else np.zeros(len(times), bool)
            if len(back):
                reset[back[j[has]]] = True
            ts = t[sel]
            k = np.searchsorted(ts, times[~has], side="right")  # else: the first frame after it
            reset[sel[k[k < len(sel)]]] = True
    # Sequential pass over the (rare) backward jumps: unwrap relative to the running maximum.
    u = np.empty(n, dtype=np.int64)
    epoch = np.empty(n, dtype=np.int64)
    d = np.zeros(n, dtype=np.int64)
    d[1:] = _wrap(seq[1:] - seq[:-1], modulus)
    # Fast path: where every step is forward (d >= 0) within a segment, u is a cumulative sum.
    e = -1
    hi = 0
    i = 0
    while i < n:
        if start[i] or reset[i]:
            e = 0 if start[i] else e + 1  # epochs count per (node, link)
            hi = int(seq[i])
            u[i] = hi
            epoch[i] = e
            i += 1
            continue
        step = int(_wrap(np.int64(int(seq[i]) - (hi % modulus)), modulus))
        if step < -window:  # the counter restarted: a node reset without a STATUS report
            reset[i] = True
            continue
        u[i] = hi + step
        epoch[i] = e
        hi = max(hi, int(u[i]))
        # Vectorised run: following frames that each step forward by >= 0 from their predecessor
        # while staying above hi can be unwrapped in one go.
        j = i + 1
        while j < n and not (start[j] or reset[j]) and d[j] >= 0:
            j += 1
        if j > i + 1:
            run = np.cumsum(d[i + 1:j]) + u[i]
            u[i + 1:j] = run
            epoch[i + 1:j] = e
            hi = max(hi, int(run[-1]))
        i = j
    return epoch, u, reset | start


def _arrived_after_newer(u: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Per frame (arrival order, epochs contiguous): a newer sample of its epoch came earlier."""
    if len(u) == 0:
        return np.zeros(0, dtype=bool)
    seg = np.cumsum(starts)
    shifted = (u - u.min()) + seg * (1 << 40)  # running max restarts at every epoch
    run_max = np.maximum.accumulate(shifted)
    back = np.zeros(len(u), dtype=bool)
    back[1:] = (shifted[1:] < run_max[:-1]) & ~starts[1:]
    return back


def _group_stats(key: np.ndarray, epoch: np.ndarray, u: np.ndarray, dup: np.ndarray, reordered: np.ndarray,
                 resets: np.ndarray, frames_per_key: dict[int, int]) -> dict[tuple[int, int], LinkStats]:
    """Per (node, link) counts; the arrays are sorted by (key, epoch, u)."""
    stats: dict[tuple[int, int], LinkStats] = {}
    if len(key) == 0:
        return stats
    bounds = np.flatnonzero(np.r_[True, key[1:] != key[:-1], True])
    for a, b in zip(bounds[:-1], bounds[1:]):
        k = int(key[a])
        keep = ~dup[a:b]
        ep, uu = epoch[a:b][keep], u[a:b][keep]
        st = LinkStats(frames=frames_per_key.get(k, b - a))
        st.samples = int(keep.sum())
        st.duplicates = int((b - a) - st.samples)
        st.reordered = int(reordered[a:b].sum())
        eb = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1], True])  # epochs are contiguous, u sorted
        for c, d_ in zip(eb[:-1], eb[1:]):
            st.lost += int(uu[d_ - 1] - uu[c] + 1 - (d_ - c))
        st.resets = int(resets[a:b].sum()) - 1
        stats[(k // 8, k % 8)] = st
    return stats


def reassemble_raw(frames: Frames, decoder: BatchDecoder | None = None, window: int = DEFAULT_WINDOW,
                   reset_times: dict[int, np.ndarray] | None = None) -> Reassembled:
    """Complete RAW samples from CAN FD frames and classic fragments of a whole recording."""
    decoder = decoder or BatchDecoder()
    parts = [_reassemble_fd(frames, decoder, window, reset_times), _reassemble_classic(frames, decoder, window, reset_times)]
    parts = [p for p in parts if len(p.samples["seq"])] or parts[:1]
    if len(parts) == 1:  # one kind of bus: already in (node, link, epoch, seq) order
        return parts[0]
    samples = {c: np.concatenate([p.samples[c] for p in parts]) for c in parts[0].samples}
    order = np.lexsort((samples["seq"], samples["epoch"], samples["link"], samples["node"]))
    samples = {c: v[order] for c, v in samples.items()}
    stats: dict[tuple[int, int], LinkStats] = {}
    for p in parts:
        for k, s in p.stats.items():
            stats.setdefault(k, LinkStats()).add(s)
    return Reassembled(samples, stats)


def _finish(cols: dict[str, np.ndarray], node, link, epoch, u, t) -> dict[str, np.ndarray]:
    out = {c: cols[c] for c in RAW_COLUMNS}
    out.update(node=node.astype(np.uint8), link=link.astype(np.uint8), epoch=epoch.astype(np.int64),
               seq=u.astype(np.int64), t_rx=t.astype(np.float64))
    return out


def _reassemble_fd(frames, decoder, window, reset_times) -> Reassembled:
    d = decoder.decode(frames, "RAW")
    key = d["node"].astype(np.int64) * 8 + d["link"]
    order = np.lexsort((d["row"], key))
    key_s = key[order]
    seq = d["seq"][order].astype(np.int64)
    epoch, u, resets = _epochs(key_s, seq, d["t"][order], d["node"][order], 1 << 16, window, reset_times)
    # Put back in order and drop duplicates.
    o2 = np.lexsort((u, epoch, key_s))
    k2, e2, u2 = key_s[o2], epoch[o2], u[o2]
    dup = np.zeros(len(o2), dtype=bool)
    dup[1:] = (k2[1:] == k2[:-1]) & (e2[1:] == e2[:-1]) & (u2[1:] == u2[:-1])
    back = _arrived_after_newer(u, resets)
    reordered_sorted = back[o2] & ~dup
    frames_per_key = {int(k): int(c) for k, c in zip(*np.unique(key, return_counts=True))}
    stats = _group_stats(k2, e2, u2, dup, reordered_sorted, resets[o2], frames_per_key)
    idx = order[o2][~dup]
    cols = {c: d[c][idx] for c in RAW_COLUMNS}
    return Reassembled(_finish(cols, d["node"][idx], d["link"][idx], e2[~dup], u2[~dup], d["t"][idx]), stats)


def _reassemble_classic(frames, decoder, window, reset_times) -> Reassembled:
    mux = decoder.decode_mux(frames, "RAW_FRAG")
    rows = np.concatenate([mux[v]["row"] for v in mux])
    frag = np.concatenate([np.full(len(mux[v]["row"]), v, np.int64) for v in mux])
    seq12 = np.concatenate([mux[v]["seq12"] for v in mux]).astype(np.int64)
    node = np.concatenate([mux[v]["node"] for v in mux]).astype(np.int64)
    link = np.concatenate([mux[v]["link"] for v in mux]).astype(np.int64)
    key = node * 8 + link
    order = np.lexsort((rows, key))
    rows, frag, seq12, node, link, key = (a[order] for a in (rows, frag, seq12, node, link, key))
    t = frames.t[rows]
    epoch, u, resets = _epochs(key, seq12, t, node, 1 << 12, min(window, 1024), reset_times)
    # Group fragments into samples: (key, epoch, u).
    o2 = np.lexsort((frag, u, epoch, key))
    k2, e2, u2, f2 = key[o2], epoch[o2], u[o2], frag[o2]
    new_sample = np.ones(len(o2), dtype=bool)
    new_sample[1:] = (k2[1:] != k2[:-1]) | (e2[1:] != e2[:-1]) | (u2[1:] != u2[:-1])
    gid = np.cumsum(new_sample) - 1
    dup_frag = np.zeros(len(o2), dtype=bool)
    dup_frag[1:] = ~new_sample[1:] & (f2[1:] == f2[:-1])
    n_groups = int(gid[-1]) + 1 if len(gid) else 0
    got = np.zeros(n_groups, dtype=np.int64)
    np.bitwise_or.at(got, gid, 1 << f2)
    cols = {c: np.full(n_groups, np.nan) for c in RAW_COLUMNS}
    t_rx = np.full(n_groups, np.nan)
    src_rows = rows[o2]
    for v in mux:
        sel = (f2 == v) & ~dup_frag
        if not sel.any():
            continue
        dec = decoder.decode_rows(frames.data[src_rows[sel]], "RAW_FRAG", v)
        for c, arr in dec.items():
            if c in cols:
                cols[c][gid[sel]] = arr
        if v == 0:
            t_rx[gid[sel]] = frames.t[src_rows[sel]]
    has_header = (got & 1) != 0
    expected = np.full(n_groups, 0b111, dtype=np.int64)
    for bit, flag in ((3, "mag_bno_stale"), (4, "mag_a_stale"), (5, "mag_b_stale")):
        expected |= np.where(cols[flag] == 0, 1 << bit, 0)
    expected |= np.where(cols["highg_present"] == 1, 1 << 6, 0)
    complete = has_header & ((got & expected) == expected)
    gk = k2[new_sample]
    ge = e2[new_sample]
    gu = u2[new_sample]
    # Stats per link: frames, duplicates (fragment repeats), incomplete samples, gaps between samples.
    stats: dict[tuple[int, int], LinkStats] = {}
    for k in np.unique(gk):
        st = LinkStats(frames=int((key == k).sum()))
        sel = gk == k
        st.samples = int((sel & complete).sum())
        st.incomplete = int((sel & ~complete).sum())
        st.duplicates = int(dup_frag[k2 == k].sum())
        for e in np.unique(ge[sel]):
            uu = gu[sel & (ge == e)]
            st.lost += int(uu.max() - uu.min() + 1 - len(uu))
        st.lost += st.incomplete
        st.resets = int(resets[key == k].sum()) - 1
        stats[(int(k) // 8, int(k) % 8)] = st
    keep = complete
    for flag in FLAGS:
        cols[flag] = np.nan_to_num(cols[flag][keep]).astype(np.int64)
    cols = {c: (v if c in FLAGS else v[keep]) for c, v in cols.items()}
    cols["sample_time_us"] = cols["sample_time_us"].astype(np.int64)
    return Reassembled(_finish(cols, gk[keep] // 8, gk[keep] % 8, ge[keep], gu[keep], t_rx[keep]), stats)


# ---------------------------------------------------------------- STATE


def reassemble_state(frames: Frames, decoder: BatchDecoder | None = None) -> dict[str, np.ndarray]:
    """Fused STATE samples (CAN FD blocks joined per node and seq): angle_j, rate_j, *_std_j."""
    decoder = decoder or BatchDecoder()
    d = decoder.decode(frames, "STATE")
    if len(d["seq"]) == 0:
        return {"node": np.zeros(0, np.uint8), "seq": np.zeros(0, np.int64), "time_us": np.zeros(0, np.int64),
                "status": np.zeros(0, np.int64), "n_joints": np.zeros(0, np.int64), "t_rx": np.zeros(0)}
    n_max = int(d["n_joints"].max())
    key = d["node"].astype(np.int64) * 65536 + d["seq"].astype(np.int64)
    # A new sample starts where the (node, seq) key changes in arrival order.
    order = np.argsort(d["row"], kind="stable")
    key_o = key[order]
    start = np.ones(len(order), dtype=bool)
    start[1:] = key_o[1:] != key_o[:-1]
    gid = np.cumsum(start) - 1
    n = int(gid[-1]) + 1
    out = {"node": d["node"][order][start], "seq": d["seq"][order][start].astype(np.int64),
           "time_us": d["time_us"][order][start].astype(np.int64),
           "status": d["status"][order][start].astype(np.int64),
           "n_joints": d["n_joints"][order][start].astype(np.int64), "t_rx": d["t"][order][start]}
    for j in range(n_max):
        for q in ("angle", "rate", "angle_std", "rate_std"):
            out[f"{q}_{j}"] = np.full(n, np.nan)
    block = d["block"][order].astype(np.int64)
    for slot in range(6):
        for q in ("angle", "rate", "angle_std", "rate_std"):
            vals = d[f"{q}_{slot}"][order]
            joint = block * 6 + slot
            for j in range(n_max):
                sel = joint == j
                out[f"{q}_{j}"][gid[sel]] = vals[sel]
    return out


# ---------------------------------------------------------------- streaming


class _LinkState:
    __slots__ = ("hi", "epoch", "started", "buffer", "emitted", "last_emitted", "stats")

    def __init__(self) -> None:
        self.hi = 0
        self.epoch = -1
        self.started = False
        self.buffer: dict[int, dict] = {}
        self.emitted: deque[int] = deque(maxlen=4 * DEFAULT_WINDOW)
        self.last_emitted: int | None = None
        self.stats = LinkStats()


class StreamReassembler:
    """Frame-by-frame reassembly for live capture; `feed` returns the samples it completes.

    Same rules as `reassemble_raw`; a sample is released once it is `window` behind the newest
    (or on `flush`)."""

    def __init__(self, decoder: BatchDecoder | None = None, window: int = DEFAULT_WINDOW) -> None:
        self.decoder = decoder or BatchDecoder()
        self.protocol = self.decoder.protocol
        self.window = window
        self.links: dict[tuple[int, int, str], _LinkState] = {}
        self._raw_plan = self.decoder._plans[("RAW", None)]
        self._frag_index = self.protocol.messages.index(self.protocol.by_name["RAW_FRAG"])
        self._raw_index = self.protocol.messages.index(self.protocol.by_name["RAW"])
        self.unknown_frames = 0

    def stats(self) -> dict[tuple[int, int], LinkStats]:
        out: dict[tuple[int, int], LinkStats] = {}
        for (node, link, _kind), st in self.links.items():
            out.setdefault((node, link), LinkStats()).add(st.stats)
        return out

    def node_reset(self, node: int) -> list[dict]:
        """A STATUS report says the node restarted: close its epochs now."""
        out = []
        for (nd, link, kind), st in self.links.items():
            if nd == node and st.started:
                out += self._drain(st, nd, link, everything=True)
                st.started = False
        return out

    def feed(self, frame_id: int, data: bytes | np.ndarray, is_fd: bool, t: float) -> list[dict]:
        if not (0 <= frame_id < 2048):
            self.unknown_frames += 1
            return []
        k = int(self.protocol.id_message[frame_id])
        node, link = int(self.protocol.id_node[frame_id]), int(self.protocol.id_link[frame_id])
        b = bytes(data)[:64]
        if k == self._raw_index and is_fd and len(b) >= 48:
            dec = self.decoder.decode_one(b, "RAW")
            return self._accept(node, link, "fd", int(dec["seq"]), 1 << 16, t, dec, None)
        if k == self._frag_index and not is_fd and len(b) >= 8:
            frag = b[0] & 0x0F
            if ("RAW_FRAG", frag) not in self.decoder._plans:
                return []
            dec = self.decoder.decode_one(b, "RAW_FRAG", frag)
            return self._accept(node, link, "classic", int(dec["seq12"]), 1 << 12, t, dec, frag)
        return []

    def _accept(self, node, link, kind, seq, modulus, t, dec, frag) -> list[dict]:
        st = self.links.setdefault((node, link, kind), _LinkState())
        st.stats.frames += 1
        out: list[dict] = []
        window = self.window if kind == "fd" else min(self.window, 1024)
        if not st.started:
            st.started = True
            st.epoch += 1
            st.stats.resets += 1 if st.epoch > 0 else 0
            st.hi = seq
            st.last_emitted = None
            st.emitted.clear()
            u = seq
        else:
            step = int((seq - st.hi % modulus + modulus // 2) % modulus - modulus // 2)
            if step < -window:  # counter restarted without a STATUS report
                out += self._drain(st, node, link, everything=True)
                st.started = False
                return out + self._accept(node, link, kind, seq, modulus, t, dec, frag)
            u = st.hi + step
        if kind == "fd":
            if u in st.buffer or u in st.emitted:
                st.stats.duplicates += 1
                return out
            if st.last_emitted is not None and u <= st.last_emitted:
                st.stats.late += 1
                return out
            if u < st.hi:
                st.stats.reordered += 1
            st.buffer[u] = {"t_rx": t, **dec}
        else:
            entry = st.buffer.setdefault(u, {"_frags": 0, "t_rx": np.nan})
            if st.last_emitted is not None and u <= st.last_emitted and not entry.get("_frags"):
                del st.buffer[u]
                st.stats.late += 1
                return out
            if entry["_frags"] & (1 << frag):
                st.stats.duplicates += 1
                return out
            entry["_frags"] |= 1 << frag
            for c, v in dec.items():
                if c not in ("frag", "seq12"):
                    entry[c] = v
            if frag == 0:
                entry["t_rx"] = t
        st.hi = max(st.hi, u)
        return out + self._drain(st, node, link, everything=False, window=window)

    def _drain(self, st: _LinkState, node: int, link: int, everything: bool, window: int | None = None) -> list[dict]:
        out = []
        limit = None if everything else st.hi - (window or self.window)
        for u in sorted(st.buffer):
            if limit is not None and u > limit:
                break
            entry = st.buffer.pop(u)
            if "_frags" in entry:
                expected = 0b111
                expected |= (0 if entry.get("mag_bno_stale", 1) else 1 << 3)
                expected |= (0 if entry.get("mag_a_stale", 1) else 1 << 4)
                expected |= (0 if entry.get("mag_b_stale", 1) else 1 << 5)
                expected |= (1 << 6) if entry.get("highg_present", 0) else 0
                if not (entry["_frags"] & 1) or (entry["_frags"] & expected) != expected:
                    st.stats.incomplete += 1
                    st.stats.lost += 1
                    self._gap(st, u)
                    continue
            self._gap(st, u)
            st.emitted.append(u)
            st.stats.samples += 1
            sample = {c: entry.get(c, np.nan) for c in RAW_COLUMNS}
            sample.update(node=node, link=link, epoch=st.epoch, seq=u, t_rx=entry["t_rx"])
            out.append(sample)
        return out

    @staticmethod
    def _gap(st: _LinkState, u: int) -> None:
        if st.last_emitted is not None and u > st.last_emitted + 1:
            st.stats.lost += u - st.last_emitted - 1
        st.last_emitted = u if st.last_emitted is None else max(st.last_emitted, u)

    def flush(self) -> list[dict]:
        out = []
        for (node, link, _kind), st in self.links.items():
            out += self._drain(st, node, link, everything=True)
        return out
