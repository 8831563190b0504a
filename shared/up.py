"""``telepick up``: the embedded default on one machine.

A Zenoh router (zenoh-python in router mode, loopback) in this process, and every built service
in a process of its own connected to it. A service that dies is reported and restarted with
exponential back-off; Ctrl-C (or SIGTERM) stops them all, politely first.

``--secure`` (``certs`` given) runs the same on the closed bus: the router on TLS with client
certificates and access control, each service with its own certificate from ``certs``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from .router import open_router, router_endpoints
from .runtime import available_services, twin_env

__all__ = ["run_up", "stop_processes"]

log = logging.getLogger("telepick.up")

BACKOFF_FIRST_S = 1.0
BACKOFF_MAX_S = 30.0
HEALTHY_AFTER_S = 30.0  # a service that ran this long starts again from the first back-off
STOP_GRACE_S = 8.0


@dataclass
class _Child:
    name: str
    command: list[str]
    process: subprocess.Popen[bytes] | None = None
    started: float = 0.0
    backoff_s: float = BACKOFF_FIRST_S
    restart_at: float | None = None
    restarts: int = 0
    env: dict[str, str] = field(default_factory=dict)

    def start(self) -> None:
        self.process = subprocess.Popen(self.command, env=self.env)
        self.started = time.monotonic()
        self.restart_at = None
        log.info("started %s (pid %d)", self.name, self.process.pid)


def _service_env(listen: str, name: str, certs: Path | None) -> dict[str, str]:
    env = {**twin_env(name, dict(os.environ)), "TELEPICK_CONNECT": listen}
    for variable in ("TELEPICK_TLS_CA", "TELEPICK_TLS_CERT", "TELEPICK_TLS_KEY"):
        env.pop(variable, None)
    if certs is not None:
        from .secure import service_cert_paths

        paths = service_cert_paths(certs, name)
        env.update(
            TELEPICK_TLS_CA=str(paths.ca.resolve()),
            TELEPICK_TLS_CERT=str(paths.certificate.resolve()),
            TELEPICK_TLS_KEY=str(paths.private_key.resolve()),
        )
    return env


def run_up(
    *,
    listen: str | None = None,
    services: Sequence[str] | None = None,
    restart: bool = True,
    certs: Path | None = None,
) -> int:
    """Run the router and the services until SIGINT/SIGTERM; returns the exit code.

    With ``certs`` the router is the secure one and every service gets its own certificate.
    """
    names = list(services or available_services())
    endpoint = router_endpoints([listen] if listen else None, secure=certs is not None)[0]
    envs = {n: _service_env(endpoint, n, certs) for n in names}  # a missing certificate fails here
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    router = open_router([endpoint], certs=certs)
    log.info("%srouter listening on %s", "secure " if certs is not None else "", endpoint)
    children = [
        _Child(n, [sys.executable, "-m", "telepick.cli", "run", n, "--connect", endpoint], env=envs[n]) for n in names
    ]
    for child in children:
        child.start()
    try:
        while not stop.wait(0.2):
            now = time.monotonic()
            for child in children:
                if child.process is not None and child.process.poll() is not None:
                    code = child.process.returncode
                    child.process = None
                    if not restart:
                        log.error("%s exited with code %s", child.name, code)
                        continue
                    if now - child.started > HEALTHY_AFTER_S:
                        child.backoff_s = BACKOFF_FIRST_S
                    child.restart_at = now + child.backoff_s
                    log.error("%s exited with code %s; restarting in %.0f s", child.name, code, child.backoff_s)
                    child.backoff_s = min(child.backoff_s * 2, BACKOFF_MAX_S)
                elif child.process is None and child.restart_at is not None and now >= child.restart_at:
                    child.restarts += 1
                    child.start()
    finally:
        _stop_all(children)
        router.close()
        log.info("all stopped")
    return 0


def _stop_all(children: Sequence[_Child]) -> None:
    stop_processes([(c.name, c.process) for c in children if c.process is not None])


def stop_processes(processes: Sequence[tuple[str, subprocess.Popen[bytes]]], grace_s: float = STOP_GRACE_S) -> None:
    """SIGTERM every running process, wait up to ``grace_s`` for all, then SIGKILL the rest."""
    running = [(name, p) for name, p in processes if p.poll() is None]
    for _, process in running:
        with contextlib.suppress(ProcessLookupError):
            process.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for name, process in running:
        try:
            process.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop in %.0f s: killing it", name, grace_s)
            process.kill()
            process.wait()
