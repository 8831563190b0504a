"""A real Zenoh router on loopback for integration tests."""

from __future__ import annotations

import contextlib
import socket
from collections.abc import Iterator

import pytest

from telepick.bus import ZenohBus
from telepick.config import BusSettings
from telepick.router import open_router


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def router_endpoint() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([endpoint])
    yield endpoint
    router.close()


@pytest.fixture
def bus_pair(router_endpoint: str) -> Iterator[tuple[ZenohBus, ZenohBus]]:
    """Two client sessions of the router, closed whatever the test did."""
    settings = BusSettings(connect=[router_endpoint])
    a, b = ZenohBus.open(settings), ZenohBus.open(settings)
    yield a, b
    for bus in (a, b):
        with contextlib.suppress(Exception):
            bus.session.close()
