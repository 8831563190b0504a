"""The service runtime on the in-memory bus: liveliness, health, logs, bad input, shutdown."""

from __future__ import annotations

import asyncio
import logging
from typing import ClassVar

import pytest

from telepick import keys
from telepick.bus import Bus, InMemoryBus
from telepick.config import ServiceSettings
from telepick.errors import ConfigError
from telepick.messages import Health, LogEvent, PointCloud, ServiceState
from telepick.runtime import load_service, serve


class EchoSettings(ServiceSettings):
    service_name: ClassVar[str] = "echo"
    health_period_s: float = 0.05


async def echo_service(settings: EchoSettings, bus: Bus) -> None:
    """Republishes every cloud it gets on another key, and logs it."""
    log = logging.getLogger("telepick.echo")
    async for cloud in bus.subscribe("telepick/c1/echo/in", PointCloud):
        log.info("got %d points", len(cloud.points))
        bus.publish("telepick/c1/echo/out", cloud)


def test_serve_declares_health_forwards_logs_and_survives_bad_payloads(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="telepick")

    async def main() -> None:
        bus = InMemoryBus()
        stop = asyncio.Event()
        health = bus.subscribe(keys.health("c1", "echo"), Health)
        logs = bus.subscribe(keys.log("c1", "echo"), LogEvent)
        out = bus.subscribe("telepick/c1/echo/out", PointCloud)
        watch = bus.watch_liveliness(keys.health("c1"))
        task = asyncio.create_task(serve("echo", EchoSettings(), bus, echo_service, stop))
        assert (await watch.next(1)).alive
        assert (await health.next(1)).state is ServiceState.STARTING
        await asyncio.sleep(0.01)

        bus.publish_raw("telepick/c1/echo/in", b"not a cloud")
        import numpy as np

        bus.publish("telepick/c1/echo/in", PointCloud(stamp_nanos=1, points=np.zeros((4, 3), np.float32)))
        assert len((await out.next(1)).points) == 4
        messages = [(await logs.next(1)).message for _ in range(3)]
        assert any("got 4 points" in m for m in messages)
        assert any("dropped a payload" in m for m in messages)
        running = await health.next(1)
        while running.counters.get("rejected", 0) == 0:
            running = await health.next(1)
        assert running.state is ServiceState.RUNNING and running.counters["rejected"] == 1

        stop.set()
        await asyncio.wait_for(task, 5)
        change = await watch.next(1)
        assert not change.alive
        states = []
        while True:
            try:
                states.append((await health.next(0.1)).state)
            except TimeoutError:
                break
        assert states[-1] is ServiceState.STOPPING

    asyncio.run(main())


def test_a_crashing_service_is_reported() -> None:
    async def broken(settings: EchoSettings, bus: Bus) -> None:
        raise RuntimeError("boom")

    async def main() -> None:
        bus = InMemoryBus()
        with pytest.raises(RuntimeError, match="boom"):
            await serve("echo", EchoSettings(), bus, broken, asyncio.Event())
        assert await bus.alive(keys.health("c1")) == []

    asyncio.run(main())


def test_unknown_service_is_refused() -> None:
    with pytest.raises(ConfigError, match="unknown service"):
        load_service("teleporter")


def test_twin_env_fills_in_what_the_environment_does_not_set() -> None:
    from telepick.detector.config import DetectorSettings
    from telepick.runtime import twin_env

    env = twin_env("fusion", {"TELEPICK_FUSION_MODEL__DEDUP_RADIUS_M": "0.005", "PATH": "/bin"})
    assert env["TELEPICK_FUSION_MODEL__DEDUP_RADIUS_M"] == "0.005" and env["PATH"] == "/bin"
    assert twin_env("robot", {}) == {}
    # every twin value is a valid setting of its service
    detector = twin_env("detector", {})
    with pytest.MonkeyPatch.context() as patch:
        for name, value in detector.items():
            patch.setenv(name, value)
        box = DetectorSettings().detection
    assert box.workspace_min_m == [-0.6, -0.4, 0.385] and box.workspace_max_m == [0.6, 0.4, 0.65]
