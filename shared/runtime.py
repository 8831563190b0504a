"""Running one service: settings, bus, liveliness, health, logs on the bus, clean shutdown.

``telepick run SERVICE`` lands here. A service package ``telepick.<name>`` provides
``service.py`` with ``Settings`` (its :class:`~telepick.config.ServiceSettings` model) and
``async def run(settings, bus)``; everything that every service needs is done once, here:

- a liveliness token at ``telepick/<cell>/health/<service>`` while the service is up;
- :class:`~telepick.messages.Health` on the same key's data side every ``health_period_s``, with the
  bus counters (payloads received, dropped, rejected);
- log records of ``telepick.*`` at INFO and above also published as LogEvent on
  ``telepick/<cell>/log/<service>``;
- SIGINT/SIGTERM cancel the service's task, which then has a moment to clean up.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import importlib.util
import logging
import signal
import threading
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from types import ModuleType
from typing import Any

from . import keys
from .bus import Bus, ZenohBus
from .config import ServiceSettings, load_settings
from .errors import ConfigError
from .messages import Health, LogEvent, ServiceState

__all__ = [
    "SERVICES", "TWIN_ENV", "BusLogHandler", "available_services", "load_service", "run_service", "serve", "twin_env",
]

log = logging.getLogger("telepick.runtime")

SERVICES = ("capture", "fusion", "detector", "objectdb", "planner", "robot", "ui")

# What the embedded twin's cell needs beyond the generic defaults, as environment variables so
# that ``telepick up``, the demo and the tests start the services alike. Detection needs the
# parts at a few mm (fusion's 1 cm default leaves 30-80 points on each) and only the table (the
# whole cell's walls, floor and ceiling cost the detector a minute and win nothing).
TWIN_ENV: dict[str, dict[str, str]] = {
    "fusion": {"TELEPICK_FUSION_MODEL__DEDUP_RADIUS_M": "0.002"},
    "detector": {
        "TELEPICK_DETECTOR_DETECTION__WORKSPACE_MIN_M": "[-0.6, -0.4, 0.385]",
        "TELEPICK_DETECTOR_DETECTION__WORKSPACE_MAX_M": "[0.6, 0.4, 0.65]",
    },
}


def twin_env(name: str, environ: dict[str, str]) -> dict[str, str]:
    """``environ`` for service ``name`` on the twin: TWIN_ENV's values where ``environ`` sets none."""
    return {**TWIN_ENV.get(name, {}), **environ}


def load_service(name: str) -> ModuleType:
    """The ``service`` module of a service package; ConfigError if there is none."""
    if name not in SERVICES:
        raise ConfigError(f"unknown service {name!r}; choose one of {', '.join(SERVICES)}")
    try:
        module = importlib.import_module(f"telepick.{name}.service")
    except ModuleNotFoundError as error:
        if error.name == f"telepick.{name}.service":
            raise ConfigError(f"service {name!r} is not built yet") from error
        raise ConfigError(
            f"service {name!r} needs {error.name}: pip install 'telepick[{name}]'"
        ) from error
    for attribute in ("Settings", "run"):
        if not hasattr(module, attribute):
            raise ConfigError(f"telepick.{name}.service has no {attribute}")
    return module


def available_services() -> list[str]:
    """Services whose package provides a ``service`` module."""
    found = []
    for name in SERVICES:
        if importlib.util.find_spec(f"telepick.{name}.service") is not None:
            found.append(name)
    return found


class BusLogHandler(logging.Handler):
    """Publishes log records as LogEvent; never recurses, never raises."""

    def __init__(self, bus: Bus, service: str, level: int = logging.INFO) -> None:
        super().__init__(level)
        self._bus = bus
        self._service = service
        self._key = keys.log(bus.cell, service)
        self._busy = threading.local()

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(self._busy, "active", False):
            return
        self._busy.active = True
        try:
            self._bus.publish(
                self._key,
                LogEvent(
                    stamp_nanos=int(record.created * 1e9),
                    service=self._service,
                    level=record.levelname,
                    logger=record.name,
                    message=record.getMessage(),
                ),
            )
        except Exception:  # a log line must never take a service down
            pass
        finally:
            self._busy.active = False


async def serve(
    name: str,
    settings: ServiceSettings,
    bus: Bus,
    run: Callable[[Any, Bus], Awaitable[None]],
    stop: asyncio.Event,
) -> None:
    """Run one service on ``bus`` until ``stop`` is set (or the service returns)."""
    cell = bus.cell
    started = time.monotonic()
    handler = BusLogHandler(bus, name)
    logging.getLogger("telepick").addHandler(handler)
    token = bus.declare_token(keys.health(cell, name))

    def health(state: ServiceState) -> None:
        bus.publish(
            keys.health(cell, name),
            Health(
                stamp_nanos=time.time_ns(),
                service=name,
                state=state,
                uptime_s=time.monotonic() - started,
                counters=bus.counters(),
            ),
        )

    async def publish_health() -> None:
        while True:
            health(ServiceState.RUNNING)
            await asyncio.sleep(settings.health_period_s)

    health(ServiceState.STARTING)
    service_task = asyncio.create_task(run(settings, bus), name=name)
    health_task = asyncio.create_task(publish_health())
    stop_task = asyncio.create_task(stop.wait())
    log.info("%s running on cell %s", name, cell)
    try:
        done, _ = await asyncio.wait({service_task, stop_task}, return_when=asyncio.FIRST_COMPLETED)
        if service_task in done and service_task.exception() is not None:
            raise service_task.exception()  # type: ignore[misc]
    finally:
        for task in (service_task, health_task, stop_task):
            task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await asyncio.wait_for(asyncio.gather(service_task, return_exceptions=True), 5.0)
        health(ServiceState.STOPPING)
        log.info("%s stopped", name)
        logging.getLogger("telepick").removeHandler(handler)
        token.undeclare()


def run_service(name: str, config: Path | None = None, *, bus_overrides: dict[str, Any] | None = None) -> int:
    """Entry point of ``telepick run``: returns the process exit code.

    ``bus_overrides`` (from ``--connect``, ``--cell``) win over the file and the environment.
    """
    module = load_service(name)
    settings = load_settings(module.Settings, config)
    if bus_overrides:
        settings = settings.model_copy(update={"bus": settings.bus.model_copy(update=bus_overrides)})

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        bus = ZenohBus.open(settings.bus)
        try:
            await serve(name, settings, bus, module.run, stop)
        finally:
            await bus.close()

    asyncio.run(main())
    return 0
