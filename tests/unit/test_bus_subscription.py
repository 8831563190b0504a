"""The receive queue's hand-off from other threads (what Zenoh's callback threads do)."""

from __future__ import annotations

import asyncio
import logging
import threading
import time

import pytest

from telepick.bus import Subscription
from telepick.errors import DecodeError
from telepick.qos import Qos, QueuePolicy


def _qos(policy: QueuePolicy, depth: int) -> Qos:
    return Qos(True, "DATA", False, policy, depth)


def _from_thread(fn: object, *args: object) -> None:
    thread = threading.Thread(target=fn, args=args)  # type: ignore[arg-type]
    thread.start()
    thread.join()


def test_keep_newest_holds_from_another_thread_while_the_consumer_is_busy() -> None:
    async def main() -> None:
        converted: list[int] = []

        def convert(i: int) -> int:
            converted.append(i)
            return i

        sub: Subscription[int] = Subscription("t", _qos(QueuePolicy.KEEP_NEWEST, 3), convert)
        _from_thread(lambda: [sub.push(i) for i in range(50)])
        assert [await sub.next(1) for _ in range(3)] == [47, 48, 49]
        assert (sub.received, sub.dropped) == (50, 47)
        assert converted == [47, 48, 49]  # frames pushed out were never converted (copied, decoded)

    asyncio.run(main())


def test_keep_all_overflow_from_another_thread_is_counted_and_logged(caplog: pytest.LogCaptureFixture) -> None:
    async def main() -> None:
        sub: Subscription[int] = Subscription("t/cmd", _qos(QueuePolicy.KEEP_ALL, 5), lambda i: i)
        _from_thread(lambda: [sub.push(i) for i in range(8)])
        with caplog.at_level(logging.ERROR, logger="telepick.bus"):
            assert [await sub.next(1) for _ in range(5)] == [0, 1, 2, 3, 4]
        assert sub.dropped == 3
        assert "t/cmd is full (5): 3 sample(s) lost" in caplog.text
        with pytest.raises(TimeoutError):
            await sub.next(0.01)

    asyncio.run(main())


def test_a_waiting_consumer_is_woken_and_nothing_is_lost_or_reordered() -> None:
    async def main() -> None:
        sub: Subscription[int] = Subscription("t", _qos(QueuePolicy.KEEP_ALL, 10_000), lambda i: i)

        def produce() -> None:
            for i in range(3000):
                sub.push(i)
                if i % 97 == 0:
                    time.sleep(0.001)  # let the consumer drain and wait again

        thread = threading.Thread(target=produce)
        thread.start()
        got = [await sub.next(5) for _ in range(3000)]
        thread.join()
        assert got == list(range(3000))
        assert sub.dropped == 0

    asyncio.run(main())


def test_timeouts_and_cancellations_do_not_lose_later_items() -> None:
    async def main() -> None:
        sub: Subscription[int] = Subscription("t", _qos(QueuePolicy.KEEP_ALL, 10), lambda i: i)
        with pytest.raises(TimeoutError):
            await sub.next(0.01)
        with pytest.raises(TimeoutError):
            await sub.next(0)
        waiting = asyncio.ensure_future(sub.next())
        await asyncio.sleep(0.01)
        waiting.cancel()
        with pytest.raises(asyncio.CancelledError):
            await waiting
        loop = asyncio.get_running_loop()
        loop.call_later(0.02, lambda: threading.Thread(target=sub.push, args=(7,)).start())
        assert await sub.next(5) == 7

    asyncio.run(main())


def test_end_from_another_thread_stops_after_the_queued_items() -> None:
    async def main() -> None:
        sub: Subscription[int] = Subscription("t", _qos(QueuePolicy.KEEP_ALL, 10), lambda i: i)

        def produce() -> None:
            for i in range(3):
                sub.push(i)
            sub.end()
            sub.push(99)  # after the end: ignored

        asyncio.get_running_loop().call_later(0.02, lambda: threading.Thread(target=produce).start())
        assert [i async for i in sub] == [0, 1, 2]
        assert sub.done

    asyncio.run(main())


def test_close_wakes_a_waiting_consumer() -> None:
    async def main() -> None:
        closed: list[bool] = []
        sub: Subscription[int] = Subscription("t", _qos(QueuePolicy.KEEP_ALL, 10), lambda i: i, lambda: closed.append(True))
        asyncio.get_running_loop().call_later(0.02, sub.close)
        with pytest.raises(StopAsyncIteration):
            await sub.next(5)
        assert closed == [True]
        sub.push(1)  # after close: ignored
        assert sub.received == 0

    asyncio.run(main())


def test_bad_items_are_counted_and_skipped_when_taken() -> None:
    def convert(i: int) -> int:
        if i % 2:
            raise DecodeError(f"odd {i}")
        return i

    async def main() -> None:
        sub: Subscription[int] = Subscription("t", _qos(QueuePolicy.KEEP_ALL, 10), convert)
        _from_thread(lambda: [sub.push(i) for i in range(5)])
        assert [await sub.next(1) for _ in range(3)] == [0, 2, 4]
        assert sub.rejected == 2

    asyncio.run(main())
