"""An asyncio client of the UR dashboard server (port 29999): the recovery's hands.

One command per line, one reply line per command. The client reconnects by itself when the
socket breaks (the controller drops dashboard clients on a network glitch or a reboot) and
never waits longer than ``timeout_s`` for a reply, so a silent controller cannot stall the
recovery.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

__all__ = ["DashboardClient", "DashboardError"]

log = logging.getLogger("telepick.robot")


class DashboardError(ConnectionError):
    """The dashboard server cannot be reached or did not answer."""


class DashboardClient:
    """``await client.command("power on")`` -> ``"Powering on"``."""

    def __init__(self, host: str, port: int = 29999, *, timeout_s: float = 2.0) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._lock = asyncio.Lock()

    async def _connect(self) -> None:
        try:
            self._reader, self._writer = await asyncio.wait_for(
                asyncio.open_connection(self.host, self.port), self.timeout_s
            )
            welcome = await asyncio.wait_for(self._reader.readline(), self.timeout_s)
        except (OSError, TimeoutError) as error:
            await self.close()
            raise DashboardError(f"dashboard {self.host}:{self.port} unreachable: {error}") from error
        log.debug("dashboard: %s", welcome.decode(errors="replace").strip())

    async def command(self, text: str) -> str:
        """Send one command; its reply without the newline (one reconnect attempt on a broken socket)."""
        async with self._lock:
            for attempt in (1, 2):
                if self._writer is None:
                    await self._connect()
                assert self._reader is not None and self._writer is not None
                try:
                    self._writer.write(text.encode() + b"\n")
                    await self._writer.drain()
                    line = await asyncio.wait_for(self._reader.readline(), self.timeout_s)
                    if not line:
                        raise ConnectionResetError("dashboard closed the connection")
                    return line.decode(errors="replace").strip()
                except (OSError, TimeoutError) as error:
                    await self.close()
                    if attempt == 2:
                        raise DashboardError(f"dashboard command {text!r} failed: {error}") from error
        raise DashboardError("unreachable")

    async def robot_mode(self) -> str:
        """``POWER_OFF``, ``IDLE``, ``RUNNING``, ... (the word after ``Robotmode:``)."""
        return (await self.command("robotmode")).split(":")[-1].strip()

    async def safety_status(self) -> str:
        """``NORMAL``, ``PROTECTIVE_STOP``, ``ROBOT_EMERGENCY_STOP``, ..."""
        return (await self.command("safetystatus")).split(":")[-1].strip()

    async def close(self) -> None:
        writer, self._writer, self._reader = self._writer, None, None
        if writer is not None:
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), 1.0)
