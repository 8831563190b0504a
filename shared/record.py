"""``telepick record``: write every sample on some key expressions to an MCAP file."""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from .bus import ZenohBus
from .config import BusSettings
from .mcapfile import RecordingWriter

__all__ = ["Recorder", "record"]

log = logging.getLogger("telepick.record")

FLUSH_PERIOD_S = 0.5


class Recorder:
    """Subscribes to ``key_exprs`` on a Zenoh session and writes each sample as it arrives.

    Samples are written from Zenoh's callback threads under the writer's lock (no queue to
    overflow); the chunk in progress is flushed every half second.
    """

    def __init__(self, session: Any, path: Path | str, key_exprs: Sequence[str]) -> None:
        self.writer = RecordingWriter(path)
        self._subscribers = [session.declare_subscriber(k, self._on_sample) for k in key_exprs]

    def _on_sample(self, sample: Any) -> None:
        received = time.time_ns()
        stamp = sample.timestamp
        published = None
        if stamp is not None:
            published = int(stamp.get_time().timestamp() * 1e9)
        self.writer.write(
            str(sample.key_expr),
            sample.payload.to_bytes(),
            str(sample.encoding),
            log_time_ns=received,
            publish_time_ns=published,
        )

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self.writer.finish()


def record(
    path: Path | str,
    key_exprs: Sequence[str],
    settings: BusSettings,
    *,
    duration_s: float | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> Recorder:
    """Record until SIGINT/SIGTERM or ``duration_s``; returns the finished recorder."""
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    bus = ZenohBus.open(settings)
    recorder = Recorder(bus.session, path, key_exprs)
    log.info("recording %s to %s", ", ".join(key_exprs), path)
    deadline = None if duration_s is None else time.monotonic() + duration_s
    try:
        while not stop.is_set():
            wait = FLUSH_PERIOD_S if deadline is None else min(FLUSH_PERIOD_S, deadline - time.monotonic())
            if wait <= 0 or stop.wait(wait):
                break
            recorder.flush()
            if on_progress:
                on_progress(recorder.writer.messages, recorder.writer.bytes)
    finally:
        recorder.close()
        bus.close_now()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    log.info("wrote %d messages (%d bytes) to %s", recorder.writer.messages, recorder.writer.bytes, path)
    return recorder
