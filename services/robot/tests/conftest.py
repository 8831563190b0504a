"""Fixtures of the UR tests: an emulated controller on a loopback address of its own.

ur-rtde hard-codes the controller's ports (30004, 29999, 30003), but every 127.x.y.z address is
loopback on Linux, so each emulator gets an address nobody else uses and tests (or two test runs
at once) never compete for a port.
"""

from __future__ import annotations

import os
import random
import socket
from collections.abc import Iterator

import pytest

from telepick.robot.ur_emulator import EmulatorProcess, spawn_emulator

UR_PORTS = (30004, 29999, 30001, 30002, 30003, 63352, 29990)


def free_loopback_address() -> str:
    """A 127.x.y.z address on which every UR port is free."""
    rng = random.Random(os.getpid() ^ random.getrandbits(32))
    for _ in range(50):
        host = f"127.{rng.randint(1, 254)}.{rng.randint(1, 254)}.{rng.randint(2, 254)}"
        try:
            for port in UR_PORTS:
                with socket.socket() as probe:
                    probe.bind((host, port))
            return host
        except OSError:
            continue
    raise RuntimeError("no free loopback address for the UR emulator")


def start_emulator(*extra: str) -> EmulatorProcess:
    host = free_loopback_address()
    return spawn_emulator(host, "--pstop-lockout", "0.3", *extra)


@pytest.fixture
def emulator() -> Iterator[EmulatorProcess]:
    """A fresh emulated UR5e (powered, brakes released) for one test."""
    pytest.importorskip("rtde_control")
    process = start_emulator()
    try:
        yield process
    finally:
        process.close()
