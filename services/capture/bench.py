"""``telepick bench twin``: how fast the twin renders and how steadily the robot reports."""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np

from telepick import keys
from telepick.bus import InMemoryBus
from telepick.messages import JointState
from telepick.robot.config import RobotSettings
from telepick.robot.scan import scan_trajectory
from telepick.robot.service import create_driver
from telepick.robot.sim import SimDriver
from telepick.robot.trajectory import JointSpline

from .config import SimCameraSettings
from .source import SimCamera

__all__ = ["bench_render", "bench_state_rate", "run_bench"]


def bench_render(*, frames: int, width: int, height: int) -> dict[str, float]:
    """Frames per second of the sim camera (ray casting + shading + depth model) along the scan."""
    driver = create_driver(RobotSettings())
    assert isinstance(driver, SimDriver)
    camera = SimCamera(SimCameraSettings().scaled(width, height), model=driver.model)
    times, positions, velocities = scan_trajectory(
        driver.model, driver.q, world_from_base=driver.world.world_from_base, table_height_m=driver.world.layout.table_height_m
    )
    spline = JointSpline.through(times, positions, velocities)
    camera.frame(driver.world, positions[0], stamp_nanos=0)  # warm up (builds the static scene)
    render_s = []
    for t in np.linspace(0, times[-1], frames):
        q = spline.sample(t)[0][0]
        start = time.perf_counter()
        camera.frame(driver.world, q, stamp_nanos=0)
        render_s.append(time.perf_counter() - start)
    seconds = np.array(render_s)
    return {
        "render_fps": float(len(seconds) / seconds.sum()),
        "render_ms_median": float(np.median(seconds) * 1e3),
        "render_ms_p95": float(np.quantile(seconds, 0.95) * 1e3),
        "width": width,
        "height": height,
    }


async def _state_rate(seconds: float) -> dict[str, float]:
    from telepick.robot import service

    bus = InMemoryBus()
    settings = RobotSettings()
    sub = bus.subscribe(keys.robot_state(settings.bus.cell), JointState)
    task = asyncio.create_task(service.run(settings, bus))
    stamps: list[int] = []
    try:
        await sub.next(timeout_s=10)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            stamps.append((await sub.next(timeout_s=5)).stamp_nanos)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    gaps = np.diff(np.array(stamps)) / 1e9
    return {
        "state_rate_hz": float(len(gaps) / gaps.sum()),
        "state_gap_ms_p99": float(np.quantile(gaps, 0.99) * 1e3),
        "state_target_hz": settings.state_rate_hz,
    }


def bench_state_rate(seconds: float) -> dict[str, float]:
    """JointState messages per second the robot service publishes (on InMemoryBus)."""
    return asyncio.run(_state_rate(seconds))


def run_bench(*, frames: int, width: int, height: int, seconds: float, as_json: bool) -> int:
    figures = {**bench_render(frames=frames, width=width, height=height), **bench_state_rate(seconds)}
    if as_json:
        print(json.dumps(figures, indent=1))
    else:
        print(f"twin render  {figures['render_fps']:.1f} fps at {width}x{height} "
              f"(median {figures['render_ms_median']:.1f} ms, p95 {figures['render_ms_p95']:.1f} ms; target >= 30)")
        print(f"robot state  {figures['state_rate_hz']:.0f} Hz (target {figures['state_target_hz']:.0f}, "
              f">= 125 required; p99 gap {figures['state_gap_ms_p99']:.1f} ms)")
    return 0
