"""The bus interface on InMemoryBus: what services' unit tests stand on."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

import numpy as np
import pytest

from telepick import keys
from telepick.bus import InMemoryBus, LivelinessChange, Request
from telepick.errors import InputError, QueryError
from telepick.messages import Health, PointCloud, ServiceState
from telepick.qos import Qos, QueuePolicy


def _cloud(n: int, stamp: int = 1) -> PointCloud:
    return PointCloud(stamp_nanos=stamp, points=np.full((n, 3), stamp, np.float32))


def _health(stamp: int) -> Health:
    return Health(stamp_nanos=stamp, service="x", state=ServiceState.RUNNING, uptime_s=0)


def test_publish_subscribe_with_wildcards() -> None:
    async def main() -> None:
        bus = InMemoryBus()
        sub = bus.subscribe("telepick/c1/fusion/*", PointCloud)
        bus.publish(keys.fusion_cloud("c1"), _cloud(5))
        bus.publish(keys.robot_state("c1"), _health(1))  # another key: not delivered
        got = await sub.next(1)
        assert got == _cloud(5)
        with pytest.raises(TimeoutError):
            await sub.next(0.05)

    asyncio.run(main())


def test_bad_payload_is_counted_and_skipped() -> None:
    async def main() -> None:
        bus = InMemoryBus()
        key = keys.fusion_frame("c1")  # an EVENT stream: keeps all
        sub = bus.subscribe(key, PointCloud)
        bus.publish_raw(key, b"\x93garbage")
        bus.publish(key, _health(3))  # valid msgpack, wrong schema
        bus.publish(key, _cloud(2))
        assert await sub.next(1) == _cloud(2)
        assert sub.rejected == 2
        assert bus.counters()["rejected"] == 2

    asyncio.run(main())


def test_keep_newest_drops_the_oldest_and_counts() -> None:
    async def main() -> None:
        bus = InMemoryBus()
        sub = bus.subscribe("t/x", Health, qos=Qos(True, "DATA", False, QueuePolicy.KEEP_NEWEST, 2))
        for i in range(5):
            bus.publish("t/x", _health(i))
        assert [(await sub.next(1)).stamp_nanos for _ in range(2)] == [3, 4]
        assert sub.dropped == 3

    asyncio.run(main())


def test_keep_all_keeps_everything_within_depth() -> None:
    async def main() -> None:
        bus = InMemoryBus()
        sub = bus.subscribe("telepick/c1/robot/stop", Health)
        for i in range(100):
            bus.publish("telepick/c1/robot/stop", _health(i))
        assert [(await sub.next(1)).stamp_nanos for _ in range(100)] == list(range(100))
        assert sub.dropped == 0

    asyncio.run(main())


def test_query_and_serve_with_several_replies_and_errors() -> None:
    async def main() -> None:
        bus = InMemoryBus()

        async def progress(request: Request) -> AsyncIterator[Health]:
            asked = request.decode(Health)
            for i in range(3):
                yield _health(asked.stamp_nanos + i)

        async def refuse(request: Request) -> Health:
            raise InputError("out of limits")

        bus.serve("telepick/c1/robot/execute", progress)
        bus.serve("telepick/c1/planner/pick", refuse)
        replies = [r.stamp_nanos async for r in bus.query("telepick/c1/robot/execute", Health, payload=_health(10))]
        assert replies == [10, 11, 12]
        with pytest.raises(QueryError, match="out of limits"):
            [r async for r in bus.query("telepick/c1/planner/pick", Health)]
        assert [r async for r in bus.query("telepick/c1/nobody", Health)] == []

    asyncio.run(main())


def test_liveliness() -> None:
    async def main() -> None:
        bus = InMemoryBus()
        token = bus.declare_token(keys.health("c1", "fusion"))
        watch = bus.watch_liveliness(keys.health("c1"))
        assert await watch.next(1) == LivelinessChange("telepick/c1/health/fusion", True)
        assert await bus.alive(keys.health("c1")) == ["telepick/c1/health/fusion"]
        token.undeclare()
        assert await watch.next(1) == LivelinessChange("telepick/c1/health/fusion", False)
        assert await bus.alive(keys.health("c1")) == []

    asyncio.run(main())


def test_closed_subscription_ends_iteration() -> None:
    async def main() -> None:
        bus = InMemoryBus()
        sub = bus.subscribe("t/x", Health)
        sub.close()
        bus.publish("t/x", _health(1))
        assert [m async for m in sub] == []

    asyncio.run(main())
