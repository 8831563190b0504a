"""A real Zenoh router on loopback for integration tests."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import pytest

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
