"""The CAN protocol as the host sees it: shared/linkfuse.dbc loaded with cantools.

Bus ids carry the node (and link): id = base + NodeStride * node + link (LinkInId) or + node.
`Protocol.address(id)` finds the message, node and link; `Protocol.decode` never raises.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cantools
import numpy as np

from ..paths import shared_file

MAX_NODE_ID = 31


@dataclass(frozen=True)
class Address:
    message: str
    node: int
    link: int


@dataclass
class Decoded:
    address: Address | None
    signals: dict[str, float] | None
    error: str | None = None


class Protocol:
    """Message lookup by bus id, and decoding that reports errors instead of raising."""

    def __init__(self, dbc_path: str | Path | None = None) -> None:
        self.path = Path(dbc_path) if dbc_path else shared_file("linkfuse.dbc")
        self.db = cantools.database.load_file(str(self.path), strict=True)
        self.messages = sorted(self.db.messages, key=lambda m: m.frame_id)
        self.by_name = {m.name: m for m in self.messages}
        # Lookup table over the 11-bit id space: message index (-1 unknown), node, link.
        self.id_message = np.full(2048, -1, dtype=np.int16)
        self.id_node = np.zeros(2048, dtype=np.uint8)
        self.id_link = np.zeros(2048, dtype=np.uint8)
        for k, m in enumerate(self.messages):
            stride = self.node_stride(m)
            if stride == 0:
                self.id_message[m.frame_id] = k
                continue
            links = stride if self.link_in_id(m) else 1
            first = 0 if m.name == "COMMAND" else 1  # node 0 only as the command broadcast
            for node in range(first, MAX_NODE_ID + 1):
                for link in range(links):
                    fid = m.frame_id + stride * node + link
                    self.id_message[fid] = k
                    self.id_node[fid] = node
                    self.id_link[fid] = link

    @staticmethod
    def _attr(m, name: str, default: int) -> int:
        attrs = m.dbc.attributes if m.dbc else {}
        return int(attrs[name].value) if name in attrs else default

    def node_stride(self, m) -> int:
        return self._attr(m, "NodeStride", 1)

    def link_in_id(self, m) -> bool:
        return bool(self._attr(m, "LinkInId", 0))

    def frame_id(self, name: str, node: int = 0, link: int = 0) -> int:
        m = self.by_name[name]
        stride = self.node_stride(m)
        if stride == 0:
            return m.frame_id
        if not (0 <= node <= MAX_NODE_ID) or (node == 0 and name != "COMMAND"):
            raise ValueError(f"node id {node} out of range 1..{MAX_NODE_ID}")
        if link and not self.link_in_id(m):
            raise ValueError(f"{name} does not carry a link in its id")
        if not (0 <= link < max(stride, 1)):
            raise ValueError(f"link {link} out of range")
        return m.frame_id + stride * node + link

    def address(self, frame_id: int) -> Address | None:
        if not (0 <= frame_id < 2048):
            return None
        k = int(self.id_message[frame_id])
        if k < 0:
            return None
        return Address(self.messages[k].name, int(self.id_node[frame_id]), int(self.id_link[frame_id]))

    def encode(self, name: str, signals: dict[str, float], node: int = 0, link: int = 0) -> tuple[int, bytes, bool]:
        """(bus id, data, is_fd) for a message; raises on values out of range (host-side input)."""
        m = self.by_name[name]
        return self.frame_id(name, node, link), m.encode(signals, scaling=True, strict=True), m.is_fd

    def decode(self, frame_id: int, data: bytes, is_fd: bool | None = None) -> Decoded:
        """Decodes one frame; unknown ids, wrong lengths and FD/classic mix-ups are errors."""
        addr = self.address(frame_id)
        if addr is None:
            return Decoded(None, None, "unknown id")
        m = self.by_name[addr.message]
        if is_fd is not None and bool(is_fd) != bool(m.is_fd):
            return Decoded(addr, None, f"{m.name} must be {'FD' if m.is_fd else 'classic'}")
        if len(data) < m.length:
            return Decoded(addr, None, f"{m.name} needs {m.length} bytes, got {len(data)}")
        try:
            sig = m.decode(bytes(data[: m.length]), decode_choices=False, scaling=True)
        except Exception as exc:  # cantools raises on e.g. unknown multiplexer values
            return Decoded(addr, None, f"{m.name}: {exc}")
        return Decoded(addr, dict(sig))


@lru_cache(maxsize=4)
def default_protocol(path: str | None = None) -> Protocol:
    return Protocol(path)
