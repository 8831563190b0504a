"""``telepick bench bus``: the typed bus against raw zenoh-python, side by side, in one run.

A Zenoh router runs in this process on loopback; the sender is a client session here, the
receiver a client session in a child process (as two services would be):

- throughput: a burst of messages, MB/s and msg/s from the first send to the last receive
  (both clocks are this machine's), and how many never arrived;
- round trip: ping on one key, the child echoes on another; p50/p99 over many trips.

Both sides stay open for the whole case and are measured in alternating rounds (throughput: the
median over rounds), so that the shared machine's changing load does not favour either.

"typed" = RGBDFrame (or a small LogEvent) through :class:`ZenohBus`: our codec on both sides,
the asyncio bridge on the receiving side, decode + re-encode in the echo. "raw" = bytes of the
same size through plain zenoh-python publishers and callbacks with the same QoS.
"raw_default_qos" = raw with Zenoh's default put QoS (congestion control DROP).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from . import qos as stream_qos
from .bus import Request, ZenohBus
from .codec import encode
from .config import BusSettings, zenoh_config
from .messages import CameraIntrinsics, LogEvent, Message, RGBDFrame
from .qos import Qos, QueuePolicy
from .router import open_router

__all__ = ["run_bench"]

WARMUP_TRIPS = 5


@dataclass
class CaseResult:
    throughput_mb_s: float
    throughput_msg_s: float
    rtt_p50_ms: float
    rtt_p99_ms: float
    lost: int
    sent: int
    payload_bytes: int


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _message(kind: str) -> Message:
    if kind == "small":  # about 90 bytes encoded
        return LogEvent(stamp_nanos=time.time_ns(), service="bench", level="INFO", logger="b", message="x")
    rng = np.random.default_rng(0)
    return RGBDFrame(
        stamp_nanos=time.time_ns(),
        frame_id="bench",
        sequence=0,
        colour=rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
        depth=rng.integers(0, 5000, (480, 640), dtype=np.uint16),
        depth_scale=1000.0,
        intrinsics=CameraIntrinsics(width=640, height=480, fx=525, fy=525, cx=319.5, cy=239.5),
    )


def _qos(name: str, count: int) -> Qos | None:
    """The stream class's wire QoS with a receive queue that holds a whole burst (so 'lost'
    counts what the transport lost), or None for Zenoh's defaults."""
    if name == "default":
        return None
    base = stream_qos.SENSOR if name == "sensor" else stream_qos.EVENT
    return Qos(base.block_when_congested, base.priority, base.express, QueuePolicy.KEEP_ALL, count + 16)


def _zenoh_kwargs(qos: Qos | None) -> dict[str, Any]:
    import zenoh

    if qos is None:
        return {}
    return {
        "congestion_control": zenoh.CongestionControl.BLOCK if qos.block_when_congested else zenoh.CongestionControl.DROP,
        "priority": getattr(zenoh.Priority, qos.priority),
        "express": qos.express,
    }


def _keys(mode: str) -> dict[str, str]:
    return {k: f"bench/{mode}/{k}" for k in ("burst", "ping", "pong", "count", "quit")}


# -- the receiving side (child process) --------------------------------------------------------
async def _typed_sink(endpoint: str, kind: str, qos_name: str, count: int) -> None:
    bus = ZenohBus.open(BusSettings(connect=[endpoint]))
    k = _keys("typed")
    qos = _qos(qos_name, count)
    model = type(_message(kind))
    state = {"count": 0, "last_ns": 0}
    burst = bus.subscribe(k["burst"], model, qos=qos)
    ping = bus.subscribe(k["ping"], model, qos=qos)
    quit_sub = bus.subscribe_raw(k["quit"])

    async def count_burst() -> None:
        async for _ in burst:
            state["count"] += 1
            state["last_ns"] = time.time_ns()

    async def echo() -> None:
        async for message in ping:
            bus.publish(k["pong"], message, qos=qos)

    async def answer(_: Request) -> LogEvent:
        return LogEvent(stamp_nanos=state["last_ns"], service="bench", level="INFO", logger="count", message=str(state["count"]))

    bus.serve(k["count"], answer)
    tasks = [asyncio.create_task(count_burst()), asyncio.create_task(echo())]
    await quit_sub.next(600)
    for task in tasks:
        task.cancel()
    await bus.close()


def _raw_sink(endpoint: str, qos_name: str, count: int) -> None:
    import zenoh

    session = zenoh.open(zenoh_config(BusSettings(connect=[endpoint])))
    k = _keys("raw")
    kwargs = _zenoh_kwargs(_qos(qos_name, count))
    state = {"count": 0, "last_ns": 0}
    lock = threading.Lock()
    done = threading.Event()

    def on_burst(sample: Any) -> None:
        sample.payload.to_bytes()  # what any consumer must do to use the payload
        with lock:
            state["count"] += 1
            state["last_ns"] = time.time_ns()

    pong = session.declare_publisher(k["pong"], **kwargs)

    def on_ping(sample: Any) -> None:
        pong.put(sample.payload.to_bytes())

    def on_count(query: Any) -> None:
        with query:
            query.reply(k["count"], f"{state['count']},{state['last_ns']}")

    subs = [
        session.declare_subscriber(k["burst"], on_burst),
        session.declare_subscriber(k["ping"], on_ping),
        session.declare_subscriber(k["quit"], lambda _: done.set()),
        session.declare_queryable(k["count"], on_count),
    ]
    done.wait(600)
    for s in subs:
        s.undeclare()
    session.close()


# -- the sending side ------------------------------------------------------------------------
def _start_sink(mode: str, endpoint: str, kind: str, qos_name: str, count: int) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "telepick.bench_bus", "--mode", mode, "--endpoint", endpoint,
         "--kind", kind, "--qos", qos_name, "--count", str(count)]
    )


def _stop(process: subprocess.Popen[bytes]) -> None:
    try:
        process.wait(5.0)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


@dataclass
class _Tally:
    """What one side measured over all its rounds."""

    size: int
    sent: int = 0
    received: int = 0
    rates: list[float] = field(default_factory=list)  # msg/s, one per round
    rtts: list[float] = field(default_factory=list)  # ms, every trip of every round

    def result(self) -> CaseResult:
        msg_s = float(np.median(self.rates))
        return CaseResult(
            throughput_mb_s=msg_s * self.size / 1e6,
            throughput_msg_s=msg_s,
            rtt_p50_ms=float(np.percentile(self.rtts, 50)),
            rtt_p99_ms=float(np.percentile(self.rtts, 99)),
            lost=self.sent - self.received,
            sent=self.sent,
            payload_bytes=self.size,
        )


async def _wait_for_count(received: Callable[[], Awaitable[tuple[int, int]]], target: int) -> tuple[int, int]:
    """Poll the receiver's running count until it reaches ``target``, or nothing more came for
    a second: (count, receive time of its last message)."""
    got, last_ns = 0, 0
    quiet_since = time.monotonic()
    while time.monotonic() - quiet_since < 1.0:
        now, now_last = await received()
        if now != got:
            got, last_ns, quiet_since = now, now_last, time.monotonic()
        if got >= target:
            break
        await asyncio.sleep(0.02)
    return got, last_ns


class _Side:
    """One way of sending (typed bus, or raw zenoh-python) to its receiver process, kept open
    for every round: a burst (throughput, loss) and a series of round trips per round."""

    def __init__(self, mode: str, endpoint: str, kind: str, qos_name: str, count: int) -> None:
        self.keys = _keys(mode)
        self.payload = encode(_message(kind))  # what the typed side's message encodes to
        self.tally = _Tally(len(self.payload))
        self._sink = _start_sink(mode, endpoint, kind, qos_name, count)

    async def ready(self) -> None:
        """Wait until the receiver's subscribers match this side's publishers."""
        raise NotImplementedError

    async def received(self) -> tuple[int, int]:
        """The receiver's running count and the receive time of its last message."""
        raise NotImplementedError

    def send_burst(self, count: int) -> None:
        raise NotImplementedError

    async def trip(self) -> float:
        """One round trip, ms."""
        raise NotImplementedError

    async def run_round(self, count: int, trips: int) -> None:
        before, _ = await self.received()
        first_ns = time.time_ns()
        self.send_burst(count)
        got, last_ns = await _wait_for_count(self.received, before + count)
        tally = self.tally
        tally.sent += count
        tally.received += got - before
        tally.rates.append((got - before) / max((last_ns - first_ns) / 1e9, 1e-9))
        for i in range(trips + WARMUP_TRIPS):
            rtt = await self.trip()
            if i >= WARMUP_TRIPS:
                tally.rtts.append(rtt)

    async def close(self) -> None:
        _stop(self._sink)


class _TypedSide(_Side):
    """RGBDFrame / LogEvent through ZenohBus on both ends."""

    def __init__(self, endpoint: str, kind: str, qos_name: str, count: int) -> None:
        super().__init__("typed", endpoint, kind, qos_name, count)
        self.message = _message(kind)
        self.qos = _qos(qos_name, count)
        self.bus = ZenohBus.open(BusSettings(connect=[endpoint]))
        self.pong = self.bus.subscribe(self.keys["pong"], type(self.message), qos=self.qos)
        for key in (self.keys["burst"], self.keys["ping"]):
            self.bus.publish_raw_prepare(key, qos=self.qos)

    async def ready(self) -> None:
        if not self.bus.wait_for_matching([self.keys["burst"], self.keys["ping"]], timeout_s=30.0):
            raise RuntimeError("the benchmark's receiver did not come up")

    async def received(self) -> tuple[int, int]:
        reply = [r async for r in self.bus.query(self.keys["count"], LogEvent, timeout_s=2.0)]
        return (int(reply[0].message), reply[0].stamp_nanos) if reply else (0, 0)

    def send_burst(self, count: int) -> None:
        for _ in range(count):
            self.bus.publish(self.keys["burst"], self.message, qos=self.qos)

    async def trip(self) -> float:
        t0 = time.perf_counter()
        self.bus.publish(self.keys["ping"], self.message, qos=self.qos)
        await self.pong.next(5.0)
        return (time.perf_counter() - t0) * 1e3

    async def close(self) -> None:
        self.bus.publish_raw(self.keys["quit"], b"")
        await self.bus.close()
        await super().close()


class _RawSide(_Side):
    """Bytes of the same size through plain zenoh-python publishers and callbacks."""

    def __init__(self, endpoint: str, kind: str, qos_name: str, count: int) -> None:
        import zenoh

        super().__init__("raw", endpoint, kind, qos_name, count)
        kwargs = _zenoh_kwargs(_qos(qos_name, count))
        self.session = zenoh.open(zenoh_config(BusSettings(connect=[endpoint])))
        self.arrived = threading.Event()
        self.pong = self.session.declare_subscriber(
            self.keys["pong"], lambda s: (s.payload.to_bytes(), self.arrived.set())
        )
        self.burst_pub = self.session.declare_publisher(self.keys["burst"], **kwargs)
        self.ping_pub = self.session.declare_publisher(self.keys["ping"], **kwargs)

    async def ready(self) -> None:
        deadline = time.monotonic() + 30.0
        while not (self.burst_pub.matching_status.matching and self.ping_pub.matching_status.matching):
            if time.monotonic() > deadline:
                raise RuntimeError("the benchmark's receiver did not come up")
            await asyncio.sleep(0.01)

    async def received(self) -> tuple[int, int]:
        def ask() -> tuple[int, int]:
            for reply in self.session.get(self.keys["count"], timeout=2.0):
                if reply.ok is not None:
                    n, last = reply.ok.payload.to_string().split(",")
                    return int(n), int(last)
            return 0, 0

        return await asyncio.to_thread(ask)

    def send_burst(self, count: int) -> None:
        for _ in range(count):
            self.burst_pub.put(self.payload)

    async def trip(self) -> float:
        self.arrived.clear()
        t0 = time.perf_counter()
        self.ping_pub.put(self.payload)
        self.arrived.wait(5.0)  # blocks the loop on purpose: nothing else runs meanwhile
        return (time.perf_counter() - t0) * 1e3

    async def close(self) -> None:
        self.session.put(self.keys["quit"], b"")
        self.pong.undeclare()
        self.session.close()
        await super().close()


async def _compare(
    endpoint: str, kind: str, qos_name: str, count: int, trips: int, rounds: int, *, raw_qos: str | None = None
) -> tuple[CaseResult, CaseResult]:
    """Typed and raw, both kept open, measured in alternating rounds (typed first in even
    rounds, raw first in odd ones), so that a change in the machine's load hits both alike."""
    typed = _TypedSide(endpoint, kind, qos_name, count)
    raw = _RawSide(endpoint, kind, raw_qos or qos_name, count)
    try:
        for side in (typed, raw):
            await side.ready()
        await asyncio.sleep(0.3)  # the receivers' pong publishers, too
        for r in range(rounds):
            for side in (typed, raw) if r % 2 == 0 else (raw, typed):
                await side.run_round(count, trips)
        return typed.tally.result(), raw.tally.result()
    finally:
        for side in (typed, raw):
            await side.close()


async def _raw_only(endpoint: str, kind: str, qos_name: str, count: int, trips: int) -> CaseResult:
    raw = _RawSide(endpoint, kind, qos_name, count)
    try:
        await raw.ready()
        await asyncio.sleep(0.3)
        await raw.run_round(count, trips)
        return raw.tally.result()
    finally:
        await raw.close()


def run_bench(
    *, as_json: bool, count_large: int = 200, count_small: int = 5000, trips: int = 40, rounds: int = 5
) -> int:
    """Run every case and print a table (or one JSON object); returns the exit code.

    Each case runs ``rounds`` rounds per side, alternating typed and raw: throughput is the
    median over rounds, round-trip percentiles are over every trip of every round.
    """
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = open_router([endpoint])
    try:
        typed, raw = asyncio.run(_compare(endpoint, "large", "sensor", count_large, trips, rounds))
        small_typed, small_raw = asyncio.run(_compare(endpoint, "small", "event", count_small, trips * 5, rounds))
        default_qos = asyncio.run(_raw_only(endpoint, "large", "default", count_large, trips))
    finally:
        router.close()
    results: dict[str, Any] = {
        "typed": asdict(typed),
        "raw": asdict(raw),
        "raw_default_qos": asdict(default_qos),
        "small": {"typed": asdict(small_typed), "raw": asdict(small_raw)},
        "rounds": rounds,
    }
    typed_d, raw_d, small = results["typed"], results["raw"], results["small"]
    results["ratios"] = {
        "throughput_typed_over_raw": typed_d["throughput_mb_s"] / raw_d["throughput_mb_s"],
        "rtt_p50_typed_over_raw": typed_d["rtt_p50_ms"] / raw_d["rtt_p50_ms"],
        "small_throughput_typed_over_raw": small["typed"]["throughput_msg_s"] / small["raw"]["throughput_msg_s"],
        "small_rtt_p50_typed_over_raw": small["typed"]["rtt_p50_ms"] / small["raw"]["rtt_p50_ms"],
    }
    if as_json:
        print(json.dumps(results, indent=1))
        return 0
    print(f"bus benchmark through a router on {endpoint}, {rounds} alternating rounds per case")
    print(f"{'case':<24}{'bytes':>9}{'MB/s':>9}{'msg/s':>9}{'p50 ms':>9}{'p99 ms':>9}{'lost':>6}")
    rows = [
        ("1.5 MB typed", typed_d),
        ("1.5 MB raw", raw_d),
        ("1.5 MB raw default QoS", results["raw_default_qos"]),
        ("64 B typed", small["typed"]),
        ("64 B raw", small["raw"]),
    ]
    for name, r in rows:
        print(
            f"{name:<24}{r['payload_bytes']:>9}{r['throughput_mb_s']:>9.1f}{r['throughput_msg_s']:>9.0f}"
            f"{r['rtt_p50_ms']:>9.3f}{r['rtt_p99_ms']:>9.3f}{r['lost']:>6}"
        )
    ratios = results["ratios"]
    print(
        f"typed/raw, 1.5 MB: throughput {ratios['throughput_typed_over_raw']:.2f}x (target >= 0.8), "
        f"p50 RTT {ratios['rtt_p50_typed_over_raw']:.2f}x (target <= 1.25)"
    )
    print(
        f"typed/raw, 64 B: throughput {ratios['small_throughput_typed_over_raw']:.2f}x, "
        f"p50 RTT {ratios['small_rtt_p50_typed_over_raw']:.2f}x"
    )
    return 0


def _sink_main() -> None:
    parser = argparse.ArgumentParser(description="receiving side of telepick bench bus")
    parser.add_argument("--mode", choices=["typed", "raw"], required=True)
    parser.add_argument("--endpoint", required=True)
    parser.add_argument("--kind", choices=["large", "small"], required=True)
    parser.add_argument("--qos", choices=["sensor", "event", "default"], required=True)
    parser.add_argument("--count", type=int, required=True)
    args = parser.parse_args()
    if args.mode == "typed":
        asyncio.run(_typed_sink(args.endpoint, args.kind, args.qos, args.count))
    else:
        _raw_sink(args.endpoint, args.qos, args.count)


if __name__ == "__main__":
    _sink_main()
