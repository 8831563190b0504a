"""``telepick bench ui``: model-update latency and 3D frame rate of the console in headless Chromium.

A real Zenoh router on loopback, a publisher session standing in for fusion and the ui service
on its own session; the console page in Debian's Chromium (WebGL on SwiftShader, the CPU).

- **latency**: a fused model of ``--points`` points is published on ``fusion/cloud``; the time
  from its stamp to the page's first frame that draws it (the page says so over its WebSocket):
  bus, decoding, decimation, transfer, upload and the draw. The first update (shader
  compilation) is left out; median and worst of the rest.
- **frame rate**: the left view orbits for a few seconds with the model loaded, once drawing every
  point it was sent (``display.max_points`` after decimation) and once with the page's point
  budget, which draws an even prefix of the shuffled cloud while the view moves.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from telepick import keys
from telepick.bus import ZenohBus
from telepick.config import BusSettings
from telepick.messages import PointCloud

__all__ = ["synthetic_cell", "run_bench"]


def synthetic_cell(points: int, *, seed: int = 0, stamp_nanos: int | None = None) -> PointCloud:
    """A cloud shaped like the twin's cell: floor, table top, walls and a few boxes on the table."""
    rng = np.random.default_rng(seed)
    parts = []
    share = {"floor": 0.3, "table": 0.3, "walls": 0.3, "objects": 0.1}
    n = {k: int(points * v) for k, v in share.items()}
    n["objects"] += points - sum(n.values())
    parts.append(np.c_[rng.uniform(-0.9, 0.9, n["floor"]), rng.uniform(-0.65, 0.65, n["floor"]), np.zeros(n["floor"])])
    parts.append(np.c_[rng.uniform(-0.6, 0.6, n["table"]), rng.uniform(-0.4, 0.4, n["table"]), np.full(n["table"], 0.4)])
    side = rng.integers(0, 2, n["walls"])
    parts.append(np.c_[np.where(side, 0.9, -0.9), rng.uniform(-0.65, 0.65, n["walls"]), rng.uniform(0, 1.2, n["walls"])])
    centres = np.array([[0.1, 0.05], [-0.2, 0.15], [0.25, -0.2], [-0.1, -0.15]])
    which = rng.integers(0, len(centres), n["objects"])
    local = rng.uniform(-0.03, 0.03, (n["objects"], 3))
    parts.append(np.c_[centres[which] + local[:, :2], 0.43 + local[:, 2]])
    cloud = np.concatenate(parts).astype(np.float32)
    colours = np.empty((len(cloud), 3), np.uint8)
    colours[:] = (np.clip(cloud[:, 2:3] * 120 + 90, 0, 255)).astype(np.uint8)
    return PointCloud(stamp_nanos=stamp_nanos or time.time_ns(), points=cloud, colours=colours)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _measure(points: int, updates: int, fps_seconds: float, max_points: int, screenshot: Path | None) -> dict[str, Any]:
    from playwright.async_api import async_playwright

    from telepick.router import open_router

    from . import service
    from .browser import launch
    from .config import UiSettings

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = open_router([endpoint])
    publisher = ZenohBus.open(BusSettings(connect=[endpoint]))
    ui_bus = ZenohBus.open(BusSettings(connect=[endpoint]))
    settings = UiSettings(http={"port": 0}, display={"max_points": max_points}, bus=BusSettings(connect=[endpoint]))
    started: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
    ui = asyncio.create_task(service.run(settings, ui_bus, started=started))
    try:
        port, console = await asyncio.wait_for(started, 30)
        clouds = [synthetic_cell(points, seed=i) for i in range(updates + 1)]
        async with async_playwright() as playwright:
            browser = await launch(playwright)
            page = await browser.new_page(viewport={"width": 1600, "height": 900})
            await page.goto(f"http://127.0.0.1:{port}/")
            await page.wait_for_function("window.telepick && window.telepick.state.ws && window.telepick.state.ws.readyState === 1")
            await page.evaluate("window.telepick.robotReady")
            key = keys.fusion_cloud(ui_bus.cell)
            for cloud in clouds:
                console.displayed.clear()
                fresh = cloud.model_copy(update={"stamp_nanos": time.time_ns()})
                publisher.publish(key, fresh)
                await asyncio.wait_for(console.displayed.wait(), 60)
                await asyncio.sleep(0.3)
            latencies = [bus for _, bus, _ in list(console.latencies_ms)[1:]]
            arrival = [local for _, _, local in list(console.latencies_ms)[1:]]
            full = await page.evaluate(f"window.telepick.measureFps({fps_seconds}, false)")
            adaptive = await page.evaluate(f"window.telepick.measureFps({fps_seconds}, true)")
            if screenshot is not None:
                await page.screenshot(path=str(screenshot))
            renderer = await page.evaluate(
                "(() => { const gl = window.telepick.views.left.renderer.getContext();"
                " const d = gl.getExtension('WEBGL_debug_renderer_info');"
                " return d ? gl.getParameter(d.UNMASKED_RENDERER_WEBGL) : 'unknown'; })()"
            )
            await browser.close()
        shown = min(points, max_points)
        return {
            "model_points": points,
            "displayed_points": shown,
            "updates": len(latencies),
            "latency_ms_median": round(statistics.median(latencies), 1),
            "latency_ms_max": round(max(latencies), 1),
            "arrival_to_display_ms_median": round(statistics.median(arrival), 1),
            "fps_all_points": round(full["fps"], 1),
            "fps_point_budget": round(adaptive["fps"], 1),
            "budget_points_drawn": int(min(adaptive["points_drawn"] or shown, shown)),
            "renderer": renderer,
        }
    finally:
        ui.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await ui
        for bus in (publisher, ui_bus):
            await bus.close()
        router.close()


def run_bench(
    *, points: int = 1_000_000, updates: int = 5, fps_seconds: float = 5.0, max_points: int | None = None,
    as_json: bool = False, screenshot: Path | None = None,
) -> int:
    """Run the benchmark and print its figures; the exit code."""
    from .config import DisplaySettings

    result = asyncio.run(
        _measure(points, updates, fps_seconds, max_points or DisplaySettings().max_points, screenshot)
    )
    if as_json:
        print(json.dumps(result))
        return 0
    print(f"console in headless Chromium ({result['renderer']})")
    print(f"  model {result['model_points']:,} points, {result['displayed_points']:,} sent to the page")
    print(
        f"  bus -> display latency: median {result['latency_ms_median']} ms, max {result['latency_ms_max']} ms "
        f"over {result['updates']} updates (arrival at the ui -> display: {result['arrival_to_display_ms_median']} ms)"
    )
    print(f"  3D view frame rate, all {result['displayed_points']:,} points: {result['fps_all_points']} frames/s")
    print(
        f"  3D view frame rate with the point budget: {result['fps_point_budget']} frames/s "
        f"({result['budget_points_drawn']:,} points drawn while moving)"
    )
    return 0
