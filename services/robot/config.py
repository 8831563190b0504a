"""Settings of the robot service (every default lives here; env: ``TELEPICK_ROBOT_*``)."""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field

from telepick.config import ServiceSettings

from .kinematics import TCP_OFFSET_M
from .scan import HOME_POSITIONS_RAD

__all__ = ["LimitSettings", "RobotSettings", "SimSettings", "WorldSettings"]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LimitSettings(_Section):
    """Joint limits the driver enforces (position and velocity are the UR5e's own)."""

    acceleration_rad_s2: float = Field(
        default=40.0, gt=0, le=40.0, description="Per-joint acceleration limit (UR accepts up to 40)"
    )
    velocity_fraction: float = Field(
        default=1.0, gt=0, le=1.0, description="Share of the UR5e's pi rad/s allowed (reduced mode)"
    )


class WorldSettings(_Section):
    """The twin's cell and the objects placed on its table."""

    seed: int = Field(default=0, ge=0, description="Seed of the object placement")
    object_count: int = Field(default=5, ge=0, le=12)
    object_names: list[str] | None = Field(default=None, description="Meshes to draw from (default: all)")
    table_height_m: float = Field(default=0.40, gt=0.1, lt=0.8)


class SimSettings(_Section):
    """The ``sim`` driver."""

    control_rate_hz: float = Field(default=500.0, ge=125.0, le=2000.0)
    initial_positions_rad: list[float] = Field(default_factory=lambda: list(HOME_POSITIONS_RAD), min_length=6, max_length=6)
    start_tolerance_rad: float = Field(default=0.01, gt=0, description="How far a t=0 waypoint may be from the arm")
    world: WorldSettings = Field(default_factory=WorldSettings)


class RobotSettings(ServiceSettings):
    """The robot service: driver choice, rates, limits, and the sim driver's twin."""

    service_name: ClassVar[str] = "robot"

    driver: Literal["sim", "ur"] = "sim"
    state_rate_hz: float = Field(default=250.0, ge=125.0, le=500.0, description="JointState publish rate")
    world_rate_hz: float = Field(default=10.0, gt=0, le=100.0, description="sim/world publish rate")
    progress_rate_hz: float = Field(default=10.0, gt=0, le=100.0, description="robot/execute progress replies")
    tcp_offset_m: float = Field(default=TCP_OFFSET_M, ge=0, le=0.3, description="tool0 -> grasp point along z")
    limits: LimitSettings = Field(default_factory=LimitSettings)
    sim: SimSettings = Field(default_factory=SimSettings)
