"""candump `.log` files: a writer that flushes on time, and a fast reader.

Line format (can-utils `candump -l`, also what python-can's CanutilsLogWriter/LogReader use):
    (1765618573.123456) can0 123#DEADBEEF          classic
    (1765618573.123456) can0 123##1DEADBEEF...      CAN FD, flags nibble (1 = BRS, 2 = ESI)
    (1765618573.123456) can0 20000080#0000000000000000   error frame (CAN_ERR_FLAG in the id)

`read_log` parses lines written in that layout with numpy, in chunks (our own sessions: a few
million frames per second); lines it does not recognise go through python-can's LogReader, one
by one, so foreign candump files still load.
"""

from __future__ import annotations

import binascii
import io
import os
import time
from pathlib import Path

import numpy as np

from ..protocol.batch import FRAME_BYTES, Frames

CAN_ERR_FLAG = 0x20000000
_HEX = np.full(256, 255, dtype=np.uint8)
for _i, _c in enumerate(b"0123456789abcdef"):
    _HEX[_c] = _i
for _i, _c in enumerate(b"ABCDEF"):
    _HEX[_c] = 10 + _i


class CandumpWriter:
    """Appends frames as candump lines; flushes to the OS at least every flush_s (default 0.1 s),
    and fsyncs every fsync_s, so a crash or SIGKILL loses at most the last flush interval."""

    def __init__(self, path: str | Path, channel: str = "can0", flush_s: float = 0.1, fsync_s: float = 1.0) -> None:
        self.path = Path(path)
        self.channel = channel
        self.flush_s = flush_s
        self.fsync_s = fsync_s
        self._f = open(self.path, "a", encoding="ascii", buffering=1 << 16)
        self._last_flush = time.monotonic()
        self._last_sync = self._last_flush
        self.frames = 0

    def write(self, t: float, frame_id: int, data: bytes, is_fd: bool, brs: bool = True,
              is_error: bool = False) -> None:
        if is_error:
            line = f"({t:017.6f}) {self.channel} {CAN_ERR_FLAG | (frame_id & 0x1FFFFFFF):08X}#{bytes(data).hex().upper()}\n"
        elif is_fd:
            line = f"({t:017.6f}) {self.channel} {frame_id:03X}##{1 if brs else 0}{bytes(data).hex().upper()}\n"
        else:
            line = f"({t:017.6f}) {self.channel} {frame_id:03X}#{bytes(data).hex().upper()}\n"
        self._f.write(line)
        self.frames += 1
        self.maybe_flush()

    def maybe_flush(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_flush >= self.flush_s:
            self._f.flush()
            self._last_flush = now
            if force or now - self._last_sync >= self.fsync_s:
                os.fsync(self._f.fileno())
                self._last_sync = now

    def close(self) -> None:
        if not self._f.closed:
            self.maybe_flush(force=True)
            self._f.close()


def _parse_fast(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, channel_len: int, buf_bytes: bytes):
    """Vectorised parse of lines '(' 17-char time ')' ' ' channel ' ' 3-hex-id '#' ['#' flag] hex."""
    n = len(starts)
    id0 = starts + 21 + channel_len  # "(" 17 ")" " " channel " " id
    ok = (ends - starts >= 24 + channel_len) & (buf[starts] == ord("(")) & (buf[starts + 18] == ord(")"))
    ok &= buf[np.minimum(id0 + 3, len(buf) - 1)] == ord("#")
    ok &= buf[np.minimum(starts + 11, len(buf) - 1)] == ord(".")
    idx = np.flatnonzero(ok)
    s = starts[idx]
    e = ends[idx]
    digits = buf[s[:, None] + np.r_[1:11, 12:18][None, :]].astype(np.int64) - 48
    ok_d = np.all((digits >= 0) & (digits <= 9), axis=1)
    sec = digits[:, :10] @ (10 ** np.arange(9, -1, -1, dtype=np.int64))
    usec = digits[:, 10:] @ (10 ** np.arange(5, -1, -1, dtype=np.int64))
    t = sec + usec * 1e-6
    i0 = id0[idx]
    nib = _HEX[buf[i0[:, None] + np.arange(3)[None, :]]].astype(np.uint32)
    ok_id = np.all(nib < 16, axis=1)
    fid = (nib[:, 0] << 8) | (nib[:, 1] << 4) | nib[:, 2]
    fd = buf[np.minimum(i0 + 4, len(buf) - 1)] == ord("#")
    d0 = np.where(fd, i0 + 6, i0 + 4)
    nhex = e - d0
    ok_len = (nhex >= 0) & (nhex % 2 == 0) & (nhex <= 2 * FRAME_BYTES)
    length = np.where(ok_len, nhex // 2, 0).astype(np.int64)
    good = ok_d & ok_id & ok_len
    # Hex payloads: one C-level unhexlify over the joined payload text, scattered back by length.
    gi = np.flatnonzero(good)
    mv = buf_bytes
    starts_d, ends_d = d0[gi].tolist(), e[gi].tolist()
    try:
        payload = binascii.unhexlify(b"".join([mv[a:b] for a, b in zip(starts_d, ends_d)]))
    except (binascii.Error, ValueError):  # a bad hex digit somewhere: check line by line
        keep = []
        for k, (a, b) in enumerate(zip(starts_d, ends_d)):
            try:
                binascii.unhexlify(mv[a:b])
                keep.append(k)
            except (binascii.Error, ValueError):
                pass
        gi = gi[np.array(keep, dtype=np.int64)]
        good = np.zeros(len(idx), dtype=bool)
        good[gi] = True
        payload = binascii.unhexlify(b"".join([mv[d0[k]:e[k]] for k in gi.tolist()]))
    lens = length[gi]
    data = np.zeros((len(gi), FRAME_BYTES), dtype=np.uint8)
    if len(gi):
        rows = np.repeat(np.arange(len(gi)), lens)
        first = np.cumsum(lens) - lens
        cols = np.arange(int(lens.sum())) - np.repeat(first, lens)
        data[rows, cols] = np.frombuffer(payload, dtype=np.uint8)
    parsed = np.zeros(n, dtype=bool)
    parsed[idx[gi]] = True
    return parsed, Frames(t[gi], fid[gi].astype(np.uint32), lens.astype(np.uint8), fd[gi], data)


def read_log(path: str | Path, chunk_lines: int = 200_000) -> Frames:
    """All frames of a candump .log: the C++ parser of the extension (linkfuse._core), with
    python-can for the lines it does not take (remote frames, oddities)."""
    try:
        from .. import _core
    except ImportError:
        return read_log_numpy(path, chunk_lines)
    text = Path(path).read_bytes()
    r = _core.parse_candump(text)
    fast = Frames(r["t"], r["id"], r["length"], r["fd"].astype(bool), r["data"], r["error"].astype(bool))
    if not r["bad_lines"]:
        return fast
    import can

    lines = text.split(b"\n")
    sub = "\n".join(lines[i].decode("ascii", "replace") for i in r["bad_lines"]) + "\n"
    msgs = list(can.CanutilsLogReader(io.StringIO(sub)))
    if not msgs:
        return fast
    all_ = Frames.concat([fast, Frames.from_messages(msgs)])
    return all_.select(np.argsort(all_.t, kind="stable"))


def read_log_numpy(path: str | Path, chunk_lines: int = 200_000) -> Frames:
    """The numpy parser (no extension needed); python-can for the lines it does not take."""
    raw = np.fromfile(str(path), dtype=np.uint8)
    if raw.size == 0:
        return Frames.empty()
    if raw[-1] != ord("\n"):  # a line cut by a crash: drop it
        last = np.flatnonzero(raw == ord("\n"))
        raw = raw[: last[-1] + 1] if len(last) else raw[:0]
    nl = np.flatnonzero(raw == ord("\n"))
    starts = np.r_[0, nl[:-1] + 1]
    ends = nl.copy()
    # strip '\r'
    cr = (ends > starts) & (raw[np.maximum(ends - 1, 0)] == ord("\r"))
    ends = ends - cr
    nonempty = ends > starts
    starts, ends = starts[nonempty], ends[nonempty]
    if len(starts) == 0:
        return Frames.empty()
    # channel name length from the first line
    first = bytes(raw[starts[0]:ends[0]])
    try:
        channel_len = first.index(b" ", 20) - 20
    except ValueError:
        channel_len = 0
    parts, slow_lines = [], []
    buf_bytes = raw.tobytes()
    for c in range(0, len(starts), chunk_lines):
        s, e = starts[c:c + chunk_lines], ends[c:c + chunk_lines]
        ok, frames = _parse_fast(raw, s, e, channel_len, buf_bytes)
        parts.append((c, ok, frames))
        slow_lines += [(c + int(i)) for i in np.flatnonzero(~ok)]
    fast = Frames.concat([p[2] for p in parts])
    if not slow_lines:
        return fast
    # Foreign or special lines (error frames, other id widths, channels): python-can, one by one.
    import can

    text = "\n".join(bytes(raw[starts[i]:ends[i]]).decode("ascii", "replace") for i in slow_lines) + "\n"
    msgs = []
    reader = can.CanutilsLogReader(io.StringIO(text))
    for m in reader:
        msgs.append(m)
    slow = Frames.from_messages(msgs) if msgs else Frames.empty()
    all_ = Frames.concat([fast, slow])
    order = np.argsort(all_.t, kind="stable")
    return all_.select(order)
