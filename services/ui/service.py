"""The ui service: the operator console's web server, one more client of the bus.

| key | model | direction |
|---|---|---|
| ``fusion/cloud``, ``fusion/mesh``, ``fusion/frame`` | PointCloud, Mesh, FrameStats | in (and queried) |
| ``detector/detections`` | Detections | in; ``detector/initialize`` queried |
| ``robot/state``, ``sim/world`` | JointState, World | in |
| ``health/*``, ``log/*`` | liveliness + Health, LogEvent | in |
| ``objectdb/objects/<name>``, ``objectdb/change`` | ObjectTemplate, ObjectChange | queried (get, put), in |
| ``robot/execute`` (scan), ``planner/pick``, ``planner/place`` | | queried |
| ``robot/stop`` | StopCommand | out, the moment Stop is pressed |

The page is served on ``http.host:http.port`` (default http://127.0.0.1:8080).
"""

from __future__ import annotations

import asyncio
import logging

from telepick.bus import Bus

from .config import UiSettings
from .console import Console
from .web import start_server

__all__ = ["Settings", "run"]

Settings = UiSettings

log = logging.getLogger("telepick.ui")


async def run(
    settings: Settings, bus: Bus, *, started: asyncio.Future[tuple[int, Console]] | None = None
) -> None:
    """Serve the console until cancelled; ``started`` gets the bound port and the console (tests)."""
    console = Console(settings, bus)
    runner, port = await start_server(console, settings.http.host, settings.http.port)
    log.info("operator console on http://%s:%d", settings.http.host, port)
    if started is not None and not started.done():
        started.set_result((port, console))
    try:
        await console.run()
    finally:
        await runner.cleanup()
