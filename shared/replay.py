"""``telepick replay``: publish a recording again, byte-identical, with its original timing."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from .bus import ZenohBus
from .errors import InputError
from .mcapfile import RecordedMessage, read_messages

__all__ = ["ReplayStats", "replay", "select_messages"]

log = logging.getLogger("telepick.replay")

# Sleep until this close to a message's time, then spin: time.sleep overshoots by ~0.1-1 ms.
SPIN_S = 0.002


@dataclass
class ReplayStats:
    published: int = 0
    late_max_ms: float = 0.0  # how far behind its recorded time the latest message went out
    loops: int = 0


def _matches(filters: Sequence[str], key: str) -> bool:
    import zenoh

    ke = zenoh.KeyExpr(key)
    return any(zenoh.KeyExpr(f).intersects(ke) for f in filters)


def select_messages(
    path: Path | str, *, key_exprs: Sequence[str] = (), start_s: float | None = None, end_s: float | None = None
) -> list[RecordedMessage]:
    """The messages of a recording in recorded order, filtered by key and by time window.

    ``start_s`` and ``end_s`` count from the recording's first message.
    """
    messages = [m for _, m in read_messages(path)]
    if not messages:
        return []
    origin = messages[0].log_time_ns
    lo = origin + int((start_s or 0.0) * 1e9)
    hi = None if end_s is None else origin + int(end_s * 1e9)
    chosen = [
        m
        for m in messages
        if m.log_time_ns >= lo and (hi is None or m.log_time_ns <= hi) and (not key_exprs or _matches(key_exprs, m.key))
    ]
    chosen.sort(key=lambda m: m.log_time_ns)  # file order is log-time order per chunk; make it total
    return chosen


def _wait_until(target: float) -> None:
    while True:
        remaining = target - time.perf_counter()
        if remaining <= 0:
            return
        if remaining > SPIN_S:
            time.sleep(remaining - SPIN_S)


def replay(
    bus: ZenohBus,
    messages: Sequence[RecordedMessage],
    *,
    rate: float = 1.0,
    loop: bool = False,
    should_stop: Callable[[], bool] = lambda: False,
    on_message: Callable[[int], None] | None = None,
    wait_for_subscribers_s: float = 3.0,
) -> ReplayStats:
    """Publish ``messages`` with their recorded relative timing divided by ``rate``."""
    if rate <= 0:
        raise InputError("--rate must be positive")
    stats = ReplayStats()
    if not messages:
        return stats
    # Declare every publisher first and give the router a moment to match them with subscribers,
    # so the first messages are not published into the void (a second was too short for a
    # loaded 2-core machine: a replay lost its first message in a CI run).
    publishers = {m.key for m in messages}
    for key in publishers:
        bus.publish_raw_prepare(key)
    bus.wait_for_matching(publishers, timeout_s=wait_for_subscribers_s)
    origin = messages[0].log_time_ns
    while not should_stop():
        start = time.perf_counter()
        for index, message in enumerate(messages):
            if should_stop():
                break
            target = start + (message.log_time_ns - origin) / 1e9 / rate
            _wait_until(target)
            bus.publish_raw(message.key, message.payload, encoding=message.encoding)
            stats.late_max_ms = max(stats.late_max_ms, (time.perf_counter() - target) * 1e3)
            stats.published += 1
            if on_message:
                on_message(index)
        stats.loops += 1
        if not loop:
            break
    return stats
