"""Shared fixtures: the protocol loaded from the project's shared/linkfuse.dbc."""

from __future__ import annotations

import numpy as np
import pytest

from linkfuse.protocol import BatchDecoder, Frames, Protocol


@pytest.fixture(scope="session")
def protocol() -> Protocol:
    return Protocol()


@pytest.fixture(scope="session")
def decoder(protocol) -> BatchDecoder:
    return BatchDecoder(protocol)


def frames_from(rows: list[tuple[float, int, bytes, bool]]) -> Frames:
    """Frames from (t, id, data, is_fd) tuples."""
    f = Frames.empty(len(rows))
    for i, (t, fid, data, fd) in enumerate(rows):
        f.t[i], f.id[i], f.length[i], f.fd[i] = t, fid, len(data), fd
        f.data[i, : len(data)] = np.frombuffer(data, np.uint8)
    return f
