"""Settings of the planner service (every default lives here; env: ``TELEPICK_PLANNER_*``)."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from pydantic import BaseModel, ConfigDict, Field

from telepick.config import ServiceSettings

from .plan import PLANNERS

__all__ = ["MotionSettings", "PlannerSettings"]


class MotionSettings(BaseModel):
    """Planning and timing of the arm's motions (see ``telepick.planner.sequence``)."""

    model_config = ConfigDict(extra="forbid")

    planner: str = Field(default="rrtconnect", description=f"OMPL planner: one of {', '.join(PLANNERS)}")
    plan_time_s: float = Field(default=1.0, gt=0, le=30, description="Solve budget per motion")
    simplify_time_s: float = Field(default=0.02, ge=0, le=5, description="Simplification budget per motion")
    resolution_rad: float = Field(default=0.02, gt=0, le=0.2, description="Collision checks along an edge")
    velocity_fraction: float = Field(default=0.6, gt=0, le=1, description="Share of the UR5e's pi rad/s (free space)")
    acceleration_rad_s2: float = Field(default=8.0, gt=0, le=40, description="Joint acceleration (free space)")
    line_velocity_fraction: float = Field(default=0.25, gt=0, le=1, description="Approach, lift, place, retreat")
    line_acceleration_rad_s2: float = Field(default=4.0, gt=0, le=40)
    approach_distance_m: float = Field(default=0.10, gt=0, le=0.3)
    lift_distance_m: float = Field(default=0.10, gt=0, le=0.3)
    margin_m: float = Field(default=0.01, ge=0, le=0.1, description="Clearance from the cell in free space")
    contact_margin_m: float = Field(default=0.003, ge=0, le=0.05, description="Clearance near the handled object")


class PlannerSettings(ServiceSettings):
    """The planner: pick and place on the bus, with the robot, fusion, detector and objectdb."""

    service_name: ClassVar[str] = "planner"

    motion: MotionSettings = Field(default_factory=MotionSettings)
    state_timeout_s: float = Field(default=5.0, gt=0, description="How long to wait for robot/state")
    query_timeout_s: float = Field(default=10.0, gt=0, description="Queries to fusion, detector, objectdb")
    octree_resolution_m: float = Field(default=0.01, gt=0, le=0.05, description="Voxel size of the cloud obstacle")
    gripper_speed_m_s: float = Field(default=0.15, ge=0.02, le=0.15)
    gripper_force_n: float = Field(default=60.0, ge=20, le=235)
    dump_dir: Path | None = Field(default=None, description="Save the inputs of failed plans here (diagnostics)")
