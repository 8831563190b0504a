"""Settings of the operator console (every default here; env: ``TELEPICK_UI_*``)."""

from __future__ import annotations

from typing import ClassVar

from pydantic import BaseModel, ConfigDict, Field

from telepick.config import ServiceSettings

__all__ = ["DisplaySettings", "HttpSettings", "TaskSettings", "UiSettings"]

# The twin's hanging mount (base z down, 1.2 m above the floor): used until sim/world says otherwise.
DEFAULT_WORLD_FROM_BASE = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, -1.0, 0.0, 0.0],
    [0.0, 0.0, -1.0, 1.2],
    [0.0, 0.0, 0.0, 1.0],
]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class HttpSettings(_Section):
    """Where the page is served. Loopback by default: put a reverse proxy with TLS in front of it."""

    host: str = Field(default="127.0.0.1", description="Address the web server binds")
    port: int = Field(default=8080, ge=0, le=65535, description="0: any free port (tests)")


class DisplaySettings(_Section):
    """What the browser is sent: decimated geometry and throttled state."""

    max_points: int = Field(
        default=400_000, ge=1_000, description="The model cloud is decimated to at most this many points"
    )
    max_triangles: int = Field(default=300_000, ge=1_000, description="The mesh is simplified below this")
    robot_rate_hz: float = Field(default=30.0, gt=0, le=120, description="Joint states sent to the page")
    status_rate_hz: float = Field(default=4.0, gt=0, le=30, description="Status summaries sent to the page")
    log_lines: int = Field(default=200, ge=10, description="Activity lines kept for a page that joins late")


class TaskSettings(_Section):
    """The operator's actions."""

    scan_speed: float = Field(default=0.5, gt=0, le=1.0, description="Share of the joint limits the scan moves at")
    scan_resets_model: bool = Field(default=True, description="Scan starts a fresh model (fusion/reset)")
    reconstruct_timeout_s: float = Field(default=120.0, gt=0)
    initialize_timeout_s: float = Field(default=120.0, gt=0)
    pick_timeout_s: float = Field(default=180.0, gt=0)
    place_timeout_s: float = Field(default=180.0, gt=0)
    objectdb_timeout_s: float = Field(default=10.0, gt=0)
    selection_radius_m: float = Field(default=0.12, gt=0, description="Region around a clicked point")


class UiSettings(ServiceSettings):
    """The operator console: a web server and one bus client."""

    service_name: ClassVar[str] = "ui"

    http: HttpSettings = Field(default_factory=HttpSettings)
    display: DisplaySettings = Field(default_factory=DisplaySettings)
    tasks: TaskSettings = Field(default_factory=TaskSettings)
    watched_services: list[str] = Field(
        default_factory=lambda: ["capture", "fusion", "detector", "objectdb", "planner", "robot"],
        description="Services whose liveliness the status panel shows",
    )
    world_from_base: list[list[float]] = Field(
        default_factory=lambda: [row[:] for row in DEFAULT_WORLD_FROM_BASE],
        description="The robot's mount in the world until the twin's sim/world gives it",
    )
