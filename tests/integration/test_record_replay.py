"""`telepick record` and `telepick replay` against plain zenoh-python clients, as outsiders use them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from telepick.bus import ZenohBus
from telepick.codec import encode, encoding_for
from telepick.config import BusSettings, zenoh_config
from telepick.mcapfile import read_info, read_messages
from telepick.messages import Health, ServiceState

pytestmark = pytest.mark.integration

# Mixed sizes, from a few bytes to a 2 MB blob, sent at uneven intervals.
SIZES = [3, 64, 1_000, 70_000, 1_536_000, 12, 2_000_000, 512, 300_000, 5]
GAPS_S = [0.0, 0.02, 0.05, 0.01, 0.03, 0.08, 0.0, 0.04, 0.02, 0.06]


def _telepick(*args: str) -> list[str]:
    return [sys.executable, "-m", "telepick.cli", *args]


def _session(endpoint: str) -> Any:
    return zenoh.open(zenoh_config(BusSettings(connect=[endpoint])))


def _wait_matching(publisher: Any, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not publisher.matching_status.matching:
        if time.monotonic() > deadline:
            raise AssertionError("nobody subscribed in time")
        time.sleep(0.02)


def _payloads() -> list[bytes]:
    rng = np.random.default_rng(7)
    return [rng.integers(0, 256, n, dtype=np.uint8).tobytes() for n in SIZES]


def _start_recorder(endpoint: str, out: Path, *keys: str) -> subprocess.Popen[bytes]:
    key_args = [a for k in keys for a in ("--keys", k)]
    with open(out.with_suffix(".log"), "wb") as log:
        return subprocess.Popen(_telepick("record", str(out), *key_args, "--connect", endpoint), stderr=log)


def _publish_mixed(session: Any, payloads: list[bytes]) -> list[float]:
    """Publish on ext/data/<i % 3>, plus one typed message; returns send times."""
    publishers = [session.declare_publisher(f"ext/data/{i}", congestion_control=zenoh.CongestionControl.BLOCK) for i in range(3)]
    for p in publishers:
        _wait_matching(p)
    sent = []
    for i, (payload, gap) in enumerate(zip(payloads, GAPS_S, strict=True)):
        time.sleep(gap)
        sent.append(time.perf_counter())
        publishers[i % 3].put(payload)
    health = Health(stamp_nanos=1, service="x", state=ServiceState.RUNNING, uptime_s=2.0)
    session.put("ext/typed", bytes(encode(health)), encoding=zenoh.Encoding(encoding_for(health)))
    return sent


def test_record_then_replay_is_byte_identical_in_order_and_timing(router_endpoint: str, tmp_path: Path) -> None:
    out = tmp_path / "mixed.mcap"
    payloads = _payloads()
    recorder = _start_recorder(router_endpoint, out, "ext/**")
    session = _session(router_endpoint)
    try:
        sent = _publish_mixed(session, payloads)
        time.sleep(0.5)
        recorder.send_signal(signal.SIGINT)
        assert recorder.wait(20) == 0, out.with_suffix(".log").read_text()

        info = json.loads(subprocess.check_output(_telepick("mcap", "info", str(out), "--json")))
        assert info["complete"] and info["messages"] == len(payloads) + 1
        assert info["schemas"] == ["system.Health/1"]
        typed = [c for c in info["channels"] if c["key"] == "ext/typed"][0]
        assert typed["message_encoding"] == "msgpack" and typed["schema"] == "system.Health/1"
        raw = [c for c in info["channels"] if c["key"] == "ext/data/0"][0]
        assert raw["schema"] == "" and raw["messages"] == 4

        # A plain subscriber receives the replay.
        received: list[tuple[str, bytes, str, float]] = []
        lock = threading.Lock()

        def on_sample(sample: Any) -> None:
            with lock:
                received.append((str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), time.perf_counter()))

        subscriber = session.declare_subscriber("ext/**", on_sample)
        replay = subprocess.run(_telepick("replay", str(out), "--connect", router_endpoint), capture_output=True, timeout=60)
        assert replay.returncode == 0, replay.stderr.decode()
        deadline = time.monotonic() + 5
        while len(received) < len(payloads) + 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        subscriber.undeclare()

        data = [r for r in received if r[0].startswith("ext/data/")]
        assert [r[1] for r in data] == payloads  # byte-identical, in order
        assert [r[0] for r in data] == [f"ext/data/{i % 3}" for i in range(len(payloads))]
        typed_sample = [r for r in received if r[0] == "ext/typed"][0]
        assert typed_sample[2] == encoding_for(Health)  # the encoding travels too
        # The recorded relative timing (log times in the file vs replayed arrival gaps).
        recorded = np.array([m.log_time_ns for c, m in read_messages(out) if c.key.startswith("ext/data/")]) / 1e9
        assert np.all(np.diff(recorded) >= 0)
        assert abs((recorded[-1] - recorded[0]) - (sent[-1] - sent[0])) < 0.2  # the recording kept the gaps
        replay_offsets = np.array([r[3] for r in data]) - data[0][3]
        errors_ms = np.abs(replay_offsets - (recorded - recorded[0])) * 1e3
        assert np.median(errors_ms) < 10.0, errors_ms
        # Large payloads take a while to copy on a loaded 2-core machine; no message goes astray.
        assert errors_ms.max() < 150.0, errors_ms
    finally:
        session.close()
        if recorder.poll() is None:
            recorder.kill()


def test_replay_rate_and_filters(router_endpoint: str, tmp_path: Path) -> None:
    out = tmp_path / "mixed.mcap"
    recorder = _start_recorder(router_endpoint, out, "ext/**")
    session = _session(router_endpoint)
    try:
        _publish_mixed(session, _payloads())
        time.sleep(0.5)
        recorder.send_signal(signal.SIGTERM)
        assert recorder.wait(20) == 0
        received: list[tuple[str, float]] = []
        subscriber = session.declare_subscriber("ext/**", lambda s: received.append((str(s.key_expr), time.perf_counter())))
        result = subprocess.run(
            _telepick("replay", str(out), "--rate", "2", "--keys", "ext/data/1", "--connect", router_endpoint),
            capture_output=True,
            timeout=60,
        )
        assert result.returncode == 0, result.stderr.decode()
        time.sleep(0.5)
        subscriber.undeclare()
        assert [k for k, _ in received] == ["ext/data/1"] * 3
        recorded = [m.log_time_ns for c, m in read_messages(out) if c.key == "ext/data/1"]
        want = (recorded[-1] - recorded[0]) / 1e9 / 2
        got = received[-1][1] - received[0][1]
        assert abs(got - want) < 0.06, (got, want)
    finally:
        session.close()


def test_a_killed_recording_keeps_all_but_its_last_chunk(router_endpoint: str, tmp_path: Path) -> None:
    out = tmp_path / "killed.mcap"
    recorder = _start_recorder(router_endpoint, out, "ext/**")
    session = _session(router_endpoint)
    try:
        publisher = session.declare_publisher("ext/data/0", congestion_control=zenoh.CongestionControl.BLOCK)
        _wait_matching(publisher)
        payloads = _payloads()
        for payload in payloads:
            publisher.put(payload)
        time.sleep(1.5)  # the recorder closes a chunk every half second
        publisher.put(b"last words, maybe lost")
        os.kill(recorder.pid, signal.SIGKILL)
        recorder.wait(10)
        info = read_info(out)
        assert not info.complete
        got = [m.payload for _, m in read_messages(out)]
        assert got[: len(payloads)] == payloads
    finally:
        session.close()


def test_typed_bus_samples_are_recorded_with_their_schema(router_endpoint: str, tmp_path: Path) -> None:
    import asyncio

    out = tmp_path / "typed.mcap"
    recorder = _start_recorder(router_endpoint, out, "telepick/c1/**")

    async def publish() -> None:
        bus = ZenohBus.open(BusSettings(connect=[router_endpoint]))
        key = "telepick/c1/robot/state_test"
        bus.publish_raw_prepare(key)
        assert bus.wait_for_matching([key], timeout_s=20)
        for i in range(5):
            bus.publish(key, Health(stamp_nanos=i, service="x", state=ServiceState.RUNNING, uptime_s=i))
        await asyncio.sleep(0.3)
        await bus.close()

    try:
        asyncio.run(publish())
        recorder.send_signal(signal.SIGINT)
        assert recorder.wait(20) == 0
        from telepick.codec import decode

        messages = [decode(m.payload, Health) for _, m in read_messages(out)]
        assert [m.stamp_nanos for m in messages] == list(range(5))
    finally:
        if recorder.poll() is None:
            recorder.kill()


def test_unreadable_files_are_refused(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"this is not an mcap file at all")
    result = subprocess.run(_telepick("mcap", "info", str(bad)), capture_output=True, timeout=30)
    assert result.returncode == 2
    assert b"not an MCAP file" in result.stderr
    result = subprocess.run(_telepick("mcap", "info", str(tmp_path / "missing.mcap")), capture_output=True, timeout=30)
    assert result.returncode == 2 and b"cannot read" in result.stderr
