"""Service health and log events."""

from __future__ import annotations

from enum import StrEnum

from pydantic import Field

from .base import Message

__all__ = ["Health", "LogEvent", "ServiceState"]


class ServiceState(StrEnum):
    STARTING = "starting"
    RUNNING = "running"
    STOPPING = "stopping"


class Health(Message):
    """A service's own account of itself: state, uptime and counters (payloads dropped, ...)."""

    schema_name = "system.Health/1"

    service: str
    state: ServiceState
    uptime_s: float = Field(ge=0)
    counters: dict[str, int] = Field(default_factory=dict)


class LogEvent(Message):
    """A log record, published so that an operator on another host sees it."""

    schema_name = "system.LogEvent/1"

    service: str
    level: str
    logger: str
    message: str
    key: str = Field(default="", description="Key expression the event is about, if any")
