"""Two real Zenoh sessions through a real router on loopback."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

import numpy as np
import pytest

from telepick import keys
from telepick.bus import Request, ZenohBus
from telepick.config import BusSettings
from telepick.errors import BusError, InputError, QueryError
from telepick.messages import CameraIntrinsics, Health, RGBDFrame, ServiceState

pytestmark = pytest.mark.integration


def _frame(sequence: int) -> RGBDFrame:
    rng = np.random.default_rng(sequence)
    return RGBDFrame(
        stamp_nanos=sequence,
        frame_id="wrist",
        sequence=sequence,
        colour=rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
        depth=rng.integers(0, 9000, (480, 640), dtype=np.uint16),
        depth_scale=1000,
        intrinsics=CameraIntrinsics(width=640, height=480, fx=525, fy=525, cx=319.5, cy=239.5),
        world_from_camera=np.eye(4),
    )


def _health(stamp: int) -> Health:
    return Health(stamp_nanos=stamp, service="t", state=ServiceState.RUNNING, uptime_s=1.0)


def test_large_frames_arrive_intact_and_in_order(bus_pair: tuple[ZenohBus, ZenohBus]) -> None:
    async def main() -> None:
        a, b = bus_pair
        key = keys.capture_rgbd("c1", "wrist")
        # Deep enough that the receiver's keep-newest policy keeps all of this burst.
        from telepick.qos import SENSOR, Qos, QueuePolicy

        qos = Qos(SENSOR.block_when_congested, SENSOR.priority, SENSOR.express, QueuePolicy.KEEP_NEWEST, 64)
        sub = b.subscribe(key, RGBDFrame, qos=qos)
        a.publish_raw_prepare(key)
        assert a.wait_for_matching([key], timeout_s=5)
        for i in range(20):
            a.publish(key, _frame(i))
        got = [await sub.next(10) for _ in range(20)]
        assert [f.sequence for f in got] == list(range(20))
        assert got[7] == _frame(7)
        assert sub.dropped == 0

    asyncio.run(main())


def test_bad_payload_over_the_network_is_dropped_not_fatal(bus_pair: tuple[ZenohBus, ZenohBus]) -> None:
    async def main() -> None:
        a, b = bus_pair
        key = keys.fusion_frame("c1")
        sub = b.subscribe(key, Health)
        a.publish_raw_prepare(key)
        assert a.wait_for_matching([key], timeout_s=5)
        a.publish_raw(key, b"\xff\xfe truncated", encoding="application/msgpack;system.Health/1")
        a.publish(key, _health(42))
        assert (await sub.next(5)).stamp_nanos == 42
        assert sub.rejected == 1

    asyncio.run(main())


def test_query_serve_with_progress_and_error_replies(bus_pair: tuple[ZenohBus, ZenohBus]) -> None:
    async def main() -> None:
        a, b = bus_pair

        async def execute(request: Request) -> AsyncIterator[Health]:
            asked = request.decode(Health)
            for i in range(3):
                await asyncio.sleep(0.01)
                yield _health(asked.stamp_nanos + i)

        async def refuse(request: Request) -> Health:
            raise InputError("joint 3 beyond its limit")

        b.serve(keys.robot_execute("c1"), execute)
        b.serve(keys.planner_pick("c1"), refuse)
        await asyncio.sleep(0.3)
        replies = [r.stamp_nanos async for r in a.query(keys.robot_execute("c1"), Health, payload=_health(100))]
        assert replies == [100, 101, 102]
        with pytest.raises(QueryError, match="joint 3"):
            [r async for r in a.query(keys.planner_pick("c1"), Health)]

    asyncio.run(main())


async def _alive_soon(bus: ZenohBus, key: str, timeout_s: float = 10.0) -> list[str]:
    """Liveliness queries race the token's propagation through the router: ask until it shows."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    while True:
        found = await bus.alive(key)
        if found or asyncio.get_running_loop().time() > deadline:
            return found
        await asyncio.sleep(0.1)


def test_liveliness_through_the_router(bus_pair: tuple[ZenohBus, ZenohBus]) -> None:
    async def main() -> None:
        a, b = bus_pair
        watch = a.watch_liveliness(keys.health("c1"))
        token = b.declare_token(keys.health("c1", "robot"))
        change = await watch.next(5)
        assert (change.key, change.alive) == ("telepick/c1/health/robot", True)
        assert await _alive_soon(a, keys.health("c1")) == ["telepick/c1/health/robot"]
        token.undeclare()
        change = await watch.next(5)
        assert (change.key, change.alive) == ("telepick/c1/health/robot", False)
        # A session that goes away takes its tokens with it.
        b.declare_token(keys.health("c1", "fusion"))
        assert (await watch.next(5)).alive
        await b.close()
        assert not (await watch.next(10)).alive
        await a.close()

    asyncio.run(main())


def test_nothing_to_connect_to_is_a_clear_error() -> None:
    from tests.integration.conftest import free_port  # noqa: F401 - same helper

    with pytest.raises(BusError, match="cannot open"):
        ZenohBus.open(BusSettings(connect=["tcp/127.0.0.1:1"], mode="client", connect_timeout_s=0))


def test_mixed_sizes_keep_publication_order_across_keys(bus_pair: tuple[ZenohBus, ZenohBus]) -> None:
    """Large payloads are put from a thread of their own; small ones must not overtake them."""

    async def main() -> None:
        a, b = bus_pair
        received = b.subscribe_raw("ext/order/*")
        keys_sent = [f"ext/order/{i % 3}" for i in range(30)]
        payloads = [bytes([i]) * (2_000_000 if i % 4 == 0 else 10) for i in range(30)]
        for key in set(keys_sent):
            a.publish_raw_prepare(key)
        assert a.wait_for_matching(set(keys_sent), timeout_s=5)
        for key, payload in zip(keys_sent, payloads, strict=True):
            a.publish_raw(key, payload)
        got = [await received.next(10) for _ in payloads]
        assert [(s.key, s.payload) for s in got] == list(zip(keys_sent, payloads, strict=True))

    asyncio.run(main())


def test_keep_newest_over_the_network_while_the_consumer_is_busy(bus_pair: tuple[ZenohBus, ZenohBus]) -> None:
    """Large frames wait in Zenoh's buffers: the queue still keeps only the newest, counts what it
    pushed out, and the frames it hands over are intact."""

    async def main() -> None:
        from telepick.qos import SENSOR, Qos, QueuePolicy

        a, b = bus_pair
        key = keys.capture_rgbd("c1", "wrist")
        qos = Qos(SENSOR.block_when_congested, SENSOR.priority, SENSOR.express, QueuePolicy.KEEP_NEWEST, 2)
        sub = b.subscribe(key, RGBDFrame, qos=qos)
        a.publish_raw_prepare(key)
        assert a.wait_for_matching([key], timeout_s=5)
        for i in range(6):
            a.publish(key, _frame(i))
        deadline = asyncio.get_running_loop().time() + 10
        while sub.received < 6 and asyncio.get_running_loop().time() < deadline:
            await asyncio.sleep(0.01)  # the consumer is "busy": it does not read
        assert (sub.received, sub.dropped) == (6, 4)
        got = [await sub.next(5) for _ in range(2)]
        assert [f.sequence for f in got] == [4, 5]
        assert got[1] == _frame(5)
        with pytest.raises(TimeoutError):
            await sub.next(0.05)

    asyncio.run(main())


@pytest.mark.parametrize("pool_mb", [32, 1, 0])
def test_large_payloads_from_shared_memory_or_the_plain_way(router_endpoint: str, pool_mb: int) -> None:
    """Frames go out of the sender's shared-memory pool when it has room; a pool too small for a
    frame (1 MB for 1.5 MB) or none at all falls back to a plain put. Every way delivers the
    same frames; small payloads never use the pool."""

    async def main() -> None:
        a = ZenohBus.open(BusSettings(connect=[router_endpoint], shared_memory_mb=pool_mb))
        b = ZenohBus.open(BusSettings(connect=[router_endpoint]))
        try:
            key = keys.capture_rgbd("c1", "wrist")
            health_key = keys.health("c1", "t")
            frames = b.subscribe(key, RGBDFrame)
            healths = b.subscribe(health_key, Health)
            a.publish_raw_prepare(key)
            a.publish_raw_prepare(health_key)
            assert a.wait_for_matching([key, health_key], timeout_s=5)
            for i in range(3):
                a.publish(key, _frame(i))
                assert await frames.next(10) == _frame(i)
            a.publish(health_key, _health(1))
            assert await healths.next(10) == _health(1)
            used, plain = a.shared_memory.sent, a.shared_memory.fallbacks
            assert (used, plain) == {32: (3, 0), 1: (0, 3), 0: (0, 0)}[pool_mb]
        finally:
            await a.close()
            await b.close()

    asyncio.run(main())
