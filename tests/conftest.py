"""Shared fixtures: the validated default config and a real in-process Zenoh router."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import pytest

from shared.bus import open_router
from shared.config import Config, load_config


def free_port() -> int:
    """A TCP port on loopback that nothing listens on right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture
def cfg() -> Config:
    return load_config()


@pytest.fixture
def router(cfg: Config) -> Iterator[str]:
    """A Zenoh router in this process on a free loopback port; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_router(cfg.bus, listen=[endpoint])
    try:
        yield endpoint
    finally:
        session.close()
