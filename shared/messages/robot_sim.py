"""Robot commands and replies beyond the trajectory, and the digital twin's world state.

- ``robot/execute`` (queryable): the request payload is a :class:`~telepick.messages.Trajectory`;
  the replies are :class:`ExecuteProgress` (several ``running`` ones, then one final outcome).
- ``robot/gripper``: a :class:`GripperCommand`, published (fire and forget) or queried (the reply
  is the :class:`GripperState` once the fingers stop).
- ``robot/stop``: a :class:`StopCommand`, published.
- ``sim/world``: :class:`World`, the twin's ground truth, published by the robot's ``sim`` driver.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Self

import numpy as np
from pydantic import Field, model_validator

from .base import Message, Pose, Struct, array_field

__all__ = [
    "Body",
    "ExecuteProgress",
    "ExecuteState",
    "GripperCommand",
    "GripperState",
    "StopCommand",
    "World",
]

JointVector = array_field(np.float64, (None,))


class ExecuteState(StrEnum):
    """Where a command stands; the last four are final outcomes."""

    RUNNING = "running"
    SUCCEEDED = "succeeded"
    STOPPED = "stopped"
    FAILED = "failed"
    REFUSED = "refused"


class ExecuteProgress(Message):
    """One reply to ``robot/execute``: progress while running, then the final outcome."""

    schema_name = "robot.ExecuteProgress/1"

    state: ExecuteState
    fraction: float = Field(ge=0, le=1, description="Share of the trajectory's duration done")
    time_from_start_s: float = Field(ge=0)
    duration_s: float = Field(ge=0)
    positions_rad: JointVector | None = None  # type: ignore[valid-type]
    message: str = ""


class GripperCommand(Message):
    """Move the 2F-85's fingers to ``width_m`` (0 = close fully) at a speed, with a force."""

    schema_name = "robot.GripperCommand/1"

    width_m: float = Field(ge=0, le=0.085)
    speed_m_s: float = Field(default=0.1, ge=0.02, le=0.15)
    force_n: float = Field(default=100.0, ge=20, le=235)


class GripperState(Message):
    """The gripper after a command: opening, what it holds, and how the command ended."""

    schema_name = "robot.GripperState/1"

    width_m: float = Field(ge=0)
    holding: str | None = None
    state: ExecuteState = ExecuteState.SUCCEEDED
    message: str = ""


class StopCommand(Message):
    """Halt the arm now (the current trajectory ends as ``stopped``)."""

    schema_name = "robot.Stop/1"

    reason: str = ""


class Body(Struct):
    """One rigid body of the twin: a shipped mesh or a box, its pose and colour."""

    name: str = Field(min_length=1)
    mesh: str = Field(default="", description="Mesh asset path in telepick.robot's assets; '' = box")
    box_size_m: array_field(np.float64, (3,)) | None = None  # type: ignore[valid-type]
    world_from_body: Pose  # type: ignore[valid-type]
    colour_rgb: tuple[float, float, float] = Field(description="Albedo, linear 0..1")
    static: bool = False

    @model_validator(mode="after")
    def _mesh_or_box(self) -> Self:
        if bool(self.mesh) == (self.box_size_m is not None):
            raise ValueError("a body has either a mesh path or a box size")
        if not all(0.0 <= c <= 1.0 for c in self.colour_rgb):
            raise ValueError("colour_rgb values must lie in [0, 1]")
        return self


class World(Message):
    """The twin's ground truth: every body's pose, the robot's mount, what the gripper holds.

    ``version`` changes whenever a body's pose changes other than by following the gripper; a
    held body's pose is ``world_from_base @ base_from_tcp @ tcp_from_held``.
    """

    schema_name = "sim.World/1"

    version: int = Field(ge=0)
    bodies: list[Body]
    world_from_base: Pose  # type: ignore[valid-type]
    holding: str | None = None
    tcp_from_held: Pose | None = None  # type: ignore[valid-type]
