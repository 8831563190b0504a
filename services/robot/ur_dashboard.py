"""An asyncio client of the UR dashboard server (port 29999): the recovery's hands.

One command per line, one reply line per command. The client reconnects by itself when the
socket breaks (the controller drops dashboard clients on a network glitch or a reboot) and
never waits longer than ``timeout_s`` for a reply, so a silent controller cannot stall the
recovery.
"""

from __future__ import annotations

from .line_client import LineClient

__all__ = ["DashboardClient", "DashboardError"]


class DashboardError(ConnectionError):
    """The dashboard server cannot be reached or did not answer."""


class DashboardClient(LineClient):
    """``await client.command("power on")`` -> ``"Powering on"``."""

    error = DashboardError
    name = "dashboard"
    greets = True

    def __init__(self, host: str, port: int = 29999, *, timeout_s: float = 2.0) -> None:
        super().__init__(host, port, timeout_s=timeout_s)

    async def command(self, text: str) -> str:
        """Send one command; its reply without the newline (one reconnect attempt on a broken socket)."""
        return await self.ask(text)

    async def robot_mode(self) -> str:
        """``POWER_OFF``, ``IDLE``, ``RUNNING``, ... (the word after ``Robotmode:``)."""
        return (await self.command("robotmode")).split(":")[-1].strip()

    async def safety_status(self) -> str:
        """``NORMAL``, ``PROTECTIVE_STOP``, ``ROBOT_EMERGENCY_STOP``, ..."""
        return (await self.command("safetystatus")).split(":")[-1].strip()
