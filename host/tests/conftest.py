"""Shared fixtures: the protocol loaded from the project's shared/linkfuse.dbc."""

from __future__ import annotations

import pytest

from linkfuse.protocol import BatchDecoder, Protocol


@pytest.fixture(scope="session")
def protocol() -> Protocol:
    return Protocol()


@pytest.fixture(scope="session")
def decoder(protocol) -> BatchDecoder:
    return BatchDecoder(protocol)
