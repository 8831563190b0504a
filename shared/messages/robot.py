"""Robot state and motion commands."""

from __future__ import annotations

from enum import StrEnum
from typing import Self

import numpy as np
from pydantic import Field, model_validator

from .base import Message, Pose, array_field

__all__ = ["JointState", "RobotMode", "SafetyStatus", "Trajectory"]

JointVector = array_field(np.float64, (None,))


class RobotMode(StrEnum):
    """What the controller is doing (the UR robot modes, reduced to what an operator needs)."""

    DISCONNECTED = "disconnected"
    POWER_OFF = "power_off"
    IDLE = "idle"
    RUNNING = "running"
    MOVING = "moving"
    FAULT = "fault"


class SafetyStatus(StrEnum):
    """The controller's safety state."""

    NORMAL = "normal"
    REDUCED = "reduced"
    PROTECTIVE_STOP = "protective_stop"
    EMERGENCY_STOP = "emergency_stop"
    FAULT = "fault"


class JointState(Message):
    """The arm's measured state at the robot rate; ``frame_id`` is the robot base."""

    schema_name = "robot.JointState/1"

    joint_names: list[str]
    positions_rad: JointVector  # type: ignore[valid-type]
    velocities_rad_s: JointVector  # type: ignore[valid-type]
    base_from_tcp: Pose  # type: ignore[valid-type]
    robot_mode: RobotMode = RobotMode.IDLE
    safety_status: SafetyStatus = SafetyStatus.NORMAL
    gripper_width_m: float = Field(default=0.085, ge=0)
    gripper_holding: str | None = Field(default=None, description="Name of the held object")

    @model_validator(mode="after")
    def _one_value_per_joint(self) -> Self:
        n = len(self.joint_names)
        if len(self.positions_rad) != n or len(self.velocities_rad_s) != n:
            raise ValueError(f"positions and velocities need one value for each of the {n} joints")
        return self


class Trajectory(Message):
    """Joint waypoints with their times; the robot interpolates between them."""

    schema_name = "planner.Trajectory/1"

    joint_names: list[str]
    positions_rad: array_field(np.float64, (None, None))  # type: ignore[valid-type]
    times_from_start_s: JointVector  # type: ignore[valid-type]
    velocities_rad_s: array_field(np.float64, (None, None)) | None = None  # type: ignore[valid-type]

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        k, n = self.positions_rad.shape
        if n != len(self.joint_names):
            raise ValueError(f"waypoints have {n} columns for {len(self.joint_names)} joints")
        if len(self.times_from_start_s) != k or k == 0:
            raise ValueError(f"need one time per waypoint: {k} waypoints, {len(self.times_from_start_s)} times")
        if not (np.isfinite(self.positions_rad).all() and np.isfinite(self.times_from_start_s).all()):
            raise ValueError("waypoints and times must be finite")
        if self.times_from_start_s[0] < 0 or np.any(np.diff(self.times_from_start_s) <= 0):
            raise ValueError("times must start at >= 0 and increase strictly")
        if self.velocities_rad_s is not None and self.velocities_rad_s.shape != (k, n):
            raise ValueError("velocities must have the shape of the waypoints")
        return self
