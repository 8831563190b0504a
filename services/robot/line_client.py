"""A reconnecting client for the controller's line protocols (dashboard, gripper socket).

One command line out, one reply line back, under a lock; a broken or silent socket is closed and
the command tried once more on a fresh connection before the error goes to the caller.
"""

from __future__ import annotations

import asyncio
import contextlib

__all__ = ["LineClient"]


class LineClient:
    """Subclasses set ``error`` (the exception they raise) and ``name`` (for messages)."""

    error: type[ConnectionError] = ConnectionError
    name = "socket"
    greets = False  # the server sends a welcome line on connect (the dashboard does)

    def __init__(self, host: str, port: int, *, timeout_s: float = 2.0) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._lock = asyncio.Lock()

    async def _connect(self) -> None:
        try:
            self._reader, self._writer = await asyncio.wait_for(
                asyncio.open_connection(self.host, self.port), self.timeout_s
            )
            if self.greets:
                await asyncio.wait_for(self._reader.readline(), self.timeout_s)
        except (OSError, TimeoutError) as error:
            await self.close()
            raise self.error(f"{self.name} {self.host}:{self.port} unreachable: {error}") from error

    async def ask(self, line: str) -> str:
        """Send one line; the reply without its newline."""
        async with self._lock:
            for attempt in (1, 2):
                if self._writer is None:
                    await self._connect()
                assert self._reader is not None and self._writer is not None
                try:
                    self._writer.write(line.encode() + b"\n")
                    await self._writer.drain()
                    reply = await asyncio.wait_for(self._reader.readline(), self.timeout_s)
                    if not reply:
                        raise ConnectionResetError(f"{self.name} closed the connection")
                    return reply.decode(errors="replace").strip()
                except (OSError, TimeoutError) as error:
                    await self.close()
                    if attempt == 2:
                        raise self.error(
                            f"{self.name} {self.host}:{self.port}: {line!r} failed: {error}"
                        ) from error
        raise self.error("unreachable")

    async def close(self) -> None:
        writer, self._writer, self._reader = self._writer, None, None
        if writer is not None:
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), 1.0)
