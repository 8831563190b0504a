"""The console's web server (aiohttp): the page, its assets, and one WebSocket per page.

| path | what |
|---|---|
| ``/`` | the console page (``static/index.html``) |
| ``/static/...`` | its scripts, styles and the vendored three.js (MIT, ``static/vendor/three/LICENSE``) |
| ``/assets/...`` | ``telepick.robot``'s data files: the UR5e + 2F-85 URDF and meshes, the twin's objects |
| ``/ws`` | server -> page: JSON state and binary geometry frames; page -> server: JSON commands |
| ``/healthz`` | ``ok`` (for a reverse proxy or a container's health check) |

Everything the page shows comes from the bus through :class:`~telepick.ui.console.Console`;
everything it asks for goes back the same way. No CDN, no internet: every file is local.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from importlib.resources import files
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from .console import Console

__all__ = ["STATIC", "make_app", "robot_assets", "start_server"]

log = logging.getLogger("telepick.ui")

STATIC = Path(__file__).resolve().parent / "static"
CONSOLE = web.AppKey("console", Console)


def robot_assets() -> Path | None:
    """The robot package's ``assets/`` folder (data files only: nothing of it is imported)."""
    try:
        path = Path(str(files("telepick.robot") / "assets"))
    except ModuleNotFoundError:
        return None
    return path if path.is_dir() else None


async def _index(request: web.Request) -> web.FileResponse:
    return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})


async def _favicon(request: web.Request) -> web.Response:
    return web.Response(status=204)


async def _healthz(request: web.Request) -> web.Response:
    return web.Response(text="ok")


async def _socket(request: web.Request) -> web.WebSocketResponse:
    console = request.app[CONSOLE]
    ws = web.WebSocketResponse(heartbeat=20.0, max_msg_size=1 << 20, compress=False)
    await ws.prepare(request)
    box = console.attach()
    jobs: set[asyncio.Task[None]] = set()

    async def send() -> None:
        while True:
            item = await box.get()
            if isinstance(item, bytes):
                await ws.send_bytes(item)
            else:
                await ws.send_str(item)

    sender = asyncio.create_task(send())
    try:
        async for message in ws:
            if message.type != WSMsgType.TEXT:
                continue
            try:
                command: Any = json.loads(message.data)
                if not isinstance(command, dict):
                    raise ValueError("not an object")
            except ValueError:
                console.say("The page sent a command the console cannot read.", "error")
                continue
            if command.get("cmd") == "stop":
                console.stop("operator pressed Stop")  # now, not after a queue of other commands
                continue
            job = asyncio.create_task(console.handle(command))
            jobs.add(job)
            job.add_done_callback(jobs.discard)
    finally:
        console.detach(box)
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError, ConnectionError, Exception):
            await sender
    return ws


def make_app(console: Console) -> web.Application:
    """The aiohttp application of one console."""
    app = web.Application()
    app[CONSOLE] = console
    app.router.add_get("/", _index)
    app.router.add_get("/healthz", _healthz)
    app.router.add_get("/favicon.ico", _favicon)
    app.router.add_get("/ws", _socket)
    app.router.add_static("/static/", STATIC, show_index=False)
    assets = robot_assets()
    if assets is not None:
        app.router.add_static("/assets/", assets, show_index=False)
    return app


async def start_server(console: Console, host: str, port: int) -> tuple[web.AppRunner, int]:
    """Serve ``console`` on ``host:port``; the runner (to clean up) and the bound port."""
    runner = web.AppRunner(make_app(console), access_log=None, handle_signals=False)
    await runner.setup()
    site = web.TCPSite(runner, host, port)
    await site.start()
    bound = port
    server = site._server  # noqa: SLF001 - aiohttp exposes the bound port only here
    if server is not None and server.sockets:
        bound = int(server.sockets[0].getsockname()[1])
    return runner, bound
