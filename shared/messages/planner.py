"""Requests to the planner and its progress replies.

- ``planner/pick`` (queryable): :class:`PickRequest` -> :class:`PlanProgress` replies, one per
  step started and finished, the last one final (``succeeded`` or ``failed`` with the reason).
- ``planner/place`` (queryable): :class:`PlaceRequest` -> :class:`PlanProgress` replies likewise.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from .base import Message, Pose, array_field

__all__ = ["PickRequest", "PlaceRequest", "PlanProgress"]

Vector3 = array_field(np.float64, (3,))


class PickRequest(Message):
    """Pick up a detected instance (an ``instance_id`` of the latest Detections)."""

    schema_name = "planner.PickRequest/1"

    instance_id: str = Field(min_length=1)


class PlaceRequest(Message):
    """Put the held object down on the surface below ``target_in_world`` (world frame, metres)."""

    schema_name = "planner.PlaceRequest/1"

    target_in_world: Vector3  # type: ignore[valid-type]


class PlanProgress(Message):
    """One reply to a pick or place: a step starting or ending, or the final outcome.

    ``robot_time_s`` and ``compute_time_s`` add up what the request took so far: the robot's
    motion and gripper time, and the planner's computing. On a place's final reply
    ``world_from_object`` is where the object was set down (the planner's belief).
    """

    schema_name = "planner.PlanProgress/1"

    action: Literal["pick", "place"]
    instance_id: str = ""
    step: str = Field(default="", description="pre-grasp, approach, close, lift, transport, place, open, retreat")
    state: Literal["planning", "running", "step_done", "succeeded", "failed"]
    message: str = ""
    robot_time_s: float = Field(default=0.0, ge=0)
    compute_time_s: float = Field(default=0.0, ge=0)
    world_from_object: Pose | None = None  # type: ignore[valid-type]
