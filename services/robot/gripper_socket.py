"""The Robotiq 2F-85 through the Robotiq URCap's socket on the controller (port 63352).

The URCap speaks text, one command per line: ``SET ACT 1`` / ``SET POS 200 SPE 255 FOR 100 GTO 1``
(reply ``ack``) and ``GET POS`` (reply ``POS 200``). Positions run 0 (open, 85 mm) to 255
(closed), speed and force 0..255 over the gripper's 20-150 mm/s and 20-235 N. ``OBJ`` says how a
move ended: 0 moving, 1 stopped on an object while opening, 2 while closing, 3 at the position.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass

from .line_client import LineClient

__all__ = ["GripperError", "GripperResult", "RobotiqSocketGripper"]

log = logging.getLogger("telepick.robot")

MAX_WIDTH_M = 0.085


class GripperError(ConnectionError):
    """The gripper socket is unreachable, refused a command or timed out."""


@dataclass(frozen=True)
class GripperResult:
    """How a gripper move ended."""

    width_m: float
    object_detected: bool
    position: int


class RobotiqSocketGripper(LineClient):
    """Activate, open and close the 2F-85 with width, speed and force."""

    error = GripperError
    name = "gripper"

    def __init__(
        self, host: str, port: int = 63352, *, timeout_s: float = 2.0, poll_s: float = 0.02
    ) -> None:
        super().__init__(host, port, timeout_s=timeout_s)
        self.poll_s = poll_s

    async def set(self, **values: int) -> None:
        line = "SET " + " ".join(f"{name.upper()} {int(value)}" for name, value in values.items())
        reply = await self.ask(line)
        if reply != "ack":
            raise GripperError(f"gripper refused {line!r}: {reply!r}")

    async def get(self, name: str) -> int:
        reply = await self.ask(f"GET {name.upper()}")
        parts = reply.split()
        if len(parts) != 2 or parts[0] != name.upper():
            raise GripperError(f"unexpected reply to GET {name}: {reply!r}")
        return int(parts[1])

    # -- the gripper --------------------------------------------------------------------------
    async def activate(self, timeout_s: float = 5.0) -> None:
        """Activate once (the 2F-85 needs it after every power cycle)."""
        if await self.get("STA") == 3:
            return
        await self.set(act=1)
        deadline = asyncio.get_running_loop().time() + timeout_s
        while await self.get("STA") != 3:
            if asyncio.get_running_loop().time() > deadline:
                raise GripperError("the gripper did not activate")
            await asyncio.sleep(self.poll_s)
        log.info("gripper activated")

    @staticmethod
    def position_of(width_m: float) -> int:
        return round(255 * (1.0 - min(max(width_m, 0.0), MAX_WIDTH_M) / MAX_WIDTH_M))

    @staticmethod
    def width_of(position: int) -> float:
        return MAX_WIDTH_M * (1.0 - position / 255.0)

    async def move(
        self, width_m: float, speed_m_s: float, force_n: float, timeout_s: float = 5.0
    ) -> GripperResult:
        """Move to ``width_m``; returns when the fingers stop (at the width or on an object)."""
        await self.activate()
        speed = round(255 * (min(max(speed_m_s, 0.02), 0.15) - 0.02) / 0.13)
        force = round(255 * (min(max(force_n, 20.0), 235.0) - 20.0) / 215.0)
        await self.set(pos=self.position_of(width_m), spe=speed, **{"for": force}, gto=1)
        deadline = asyncio.get_running_loop().time() + timeout_s
        await asyncio.sleep(self.poll_s)
        while (obj := await self.get("OBJ")) == 0:
            if asyncio.get_running_loop().time() > deadline:
                raise GripperError("the gripper did not stop in time")
            await asyncio.sleep(self.poll_s)
        position = await self.get("POS")
        return GripperResult(self.width_of(position), obj in (1, 2), position)
