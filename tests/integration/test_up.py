"""`telepick up`: a router plus services as processes; a dead service is reported and restarted."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from telepick import keys
from telepick.bus import ZenohBus
from telepick.config import BusSettings

from .conftest import free_port

pytestmark = pytest.mark.integration


def _child_pids(pattern: str) -> list[int]:
    out = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def test_up_restarts_a_service_that_dies_and_stops_all_on_sigint(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log_path = tmp_path / "up.log"
    env = {**os.environ, "TELEPICK_OBJECTDB_DATABASE_PATH": str(tmp_path / "objects.sqlite")}
    with open(log_path, "wb") as log:
        up = subprocess.Popen(
            [sys.executable, "-m", "telepick.cli", "up", "--listen", endpoint, "--services", "robot"],
            stderr=log,
            env=env,
        )

    async def watch() -> None:
        bus = ZenohBus.open(BusSettings(connect=[endpoint]))
        try:
            changes = bus.watch_liveliness(keys.health("c1", "robot"))
            deadline = time.monotonic() + 60
            while not (await changes.next(max(0.1, deadline - time.monotonic()))).alive:
                pass
            pids = _child_pids(f"telepick.cli run robot --connect {endpoint}")
            assert len(pids) == 1
            os.kill(pids[0], signal.SIGKILL)
            assert not (await changes.next(20)).alive  # gone with its session
            assert (await changes.next(60)).alive  # and back, restarted by `up`
            assert _child_pids(f"telepick.cli run robot --connect {endpoint}") != pids
        finally:
            await bus.close()

    try:
        asyncio.run(watch())
        up.send_signal(signal.SIGINT)
        assert up.wait(30) == 0
        text = log_path.read_text()
        assert "robot exited with code -9; restarting in 1 s" in text
        assert "all stopped" in text
        assert _child_pids(f"telepick.cli run robot --connect {endpoint}") == []
    finally:
        if up.poll() is None:
            up.kill()
