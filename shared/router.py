"""The Zenoh router that the embedded default and the tests run (zenoh-python in router mode).

Open (``telepick router``: plain TCP on loopback, for one machine and the tests) or secure
(``telepick router --secure --certs DIR``: TLS with client certificates and access control, see
:mod:`telepick.secure`).
"""

from __future__ import annotations

import json
import logging
import signal
import threading
from pathlib import Path
from typing import Any

from .config import DEFAULT_ENDPOINT, BusSettings, zenoh_config
from .errors import BusError, ConfigError

__all__ = ["open_router", "router_endpoints", "run_router"]

log = logging.getLogger("telepick.router")


def _secure_config(certs: Path, listen: list[str], connect: list[str]) -> Any:
    import zenoh

    from .certs import ROUTER_NAME
    from .secure import secure_router_config, service_cert_paths

    paths = service_cert_paths(certs, ROUTER_NAME)
    try:
        return zenoh.Config.from_json5(json.dumps(secure_router_config(paths, listen=listen, connect=connect)))
    except Exception as error:  # zenoh's ZError
        raise ConfigError(f"invalid secure router configuration: {error}") from error


def router_endpoints(listen: list[str] | None, *, secure: bool) -> list[str]:
    """``listen``, or the default endpoint of an open or a secure router."""
    from .secure import DEFAULT_SECURE_ENDPOINT

    return list(listen or [DEFAULT_SECURE_ENDPOINT if secure else DEFAULT_ENDPOINT])


def open_router(
    listen: list[str] | None = None, *, connect: list[str] | None = None, certs: Path | None = None
) -> Any:
    """Open a router session listening on ``listen``.

    Without ``certs``: plain, on the local endpoint by default. With ``certs`` (a directory from
    ``telepick certs``): TLS only, client certificates required, access control on, on
    ``tls/127.0.0.1:7447`` by default.
    """
    import zenoh

    endpoints = router_endpoints(listen, secure=certs is not None)
    if certs is not None:
        config = _secure_config(Path(certs), endpoints, connect or [])
    else:
        config = zenoh_config(BusSettings(mode="router", listen=endpoints, connect=connect or [], tls=None))
    try:
        return zenoh.open(config)
    except Exception as error:
        raise BusError(f"cannot start a Zenoh router on {endpoints}: {error}") from error


def run_router(
    listen: list[str] | None = None, *, connect: list[str] | None = None, certs: Path | None = None
) -> None:
    """Run a router until SIGINT or SIGTERM."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = open_router(listen, connect=connect, certs=certs)
    log.info(
        "%srouter %s listening on %s",
        "secure " if certs is not None else "",
        session.info.zid(),
        ", ".join(router_endpoints(listen, secure=certs is not None)),
    )
    try:
        stop.wait()
    finally:
        session.close()
        log.info("router stopped")
