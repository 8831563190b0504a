"""The Zenoh router that the embedded default and the tests run (zenoh-python in router mode)."""

from __future__ import annotations

import logging
import signal
import threading
from typing import Any

from .config import DEFAULT_ENDPOINT, BusSettings, zenoh_config
from .errors import BusError

__all__ = ["open_router", "run_router"]

log = logging.getLogger("telepick.router")


def open_router(listen: list[str] | None = None, *, connect: list[str] | None = None) -> Any:
    """Open a router session listening on ``listen`` (default the local endpoint)."""
    import zenoh

    settings = BusSettings(mode="router", listen=listen or [DEFAULT_ENDPOINT], connect=connect or [])
    try:
        return zenoh.open(zenoh_config(settings))
    except Exception as error:
        raise BusError(f"cannot start a Zenoh router on {settings.listen}: {error}") from error


def run_router(listen: list[str] | None = None, *, connect: list[str] | None = None) -> None:
    """Run a router until SIGINT or SIGTERM."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = open_router(listen, connect=connect)
    log.info("router %s listening on %s", session.info.zid(), ", ".join(listen or [DEFAULT_ENDPOINT]))
    try:
        stop.wait()
    finally:
        session.close()
        log.info("router stopped")
