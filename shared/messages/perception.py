"""The object library, detections and fusion's per-frame statistics."""

from __future__ import annotations

from typing import Self

import numpy as np
from pydantic import Field, model_validator

from .base import Message, Pose, Struct, array_field

__all__ = ["Detection", "Detections", "FrameStats", "ObjectTemplate", "TemplateGrasps"]

Points = array_field(np.float32, (None, 3))
Vector3 = array_field(np.float64, (3,))


class TemplateGrasps(Struct):
    """Gripper grasps of a template, in its frame: computed once per version, stored with it.

    ``object_from_tcp[i]`` is the TCP pose of grasp ``i`` (x the closing axis, z the approach),
    ``width_m[i]`` the opening it closes to and ``quality[i]`` its antipodal quality (0..1).
    """

    object_from_tcp: array_field(np.float64, (None, 4, 4))  # type: ignore[valid-type]
    width_m: array_field(np.float64, (None,))  # type: ignore[valid-type]
    quality: array_field(np.float64, (None,))  # type: ignore[valid-type]

    @model_validator(mode="after")
    def _same_length(self) -> Self:
        if not len(self.object_from_tcp) == len(self.width_m) == len(self.quality):
            raise ValueError("object_from_tcp, width_m and quality need one row per grasp")
        return self


class ObjectTemplate(Message):
    """An object the detector searches for: its cloud (object frame) and what the operator said of it."""

    schema_name = "objectdb.ObjectTemplate/1"

    name: str = Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.-]+$")
    material: str = ""
    colour: str = ""
    notes: str = ""
    points: Points  # type: ignore[valid-type]
    normals: Points | None = None  # type: ignore[valid-type]
    colours: array_field(np.uint8, (None, 3)) | None = None  # type: ignore[valid-type]
    mesh_vertices: Points | None = None  # type: ignore[valid-type]
    mesh_triangles: array_field(np.int32, (None, 3)) | None = None  # type: ignore[valid-type]
    grasps: TemplateGrasps | None = Field(default=None, description="For this version; dropped by a new one")
    version: int = Field(default=1, ge=1)
    created_nanos: int = Field(default=0, ge=0)
    updated_nanos: int = Field(default=0, ge=0)

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        n = len(self.points)
        if n == 0:
            raise ValueError("a template needs at least one point")
        for name in ("normals", "colours"):
            extra = getattr(self, name)
            if extra is not None and len(extra) != n:
                raise ValueError(f"{name} has {len(extra)} rows for {n} points")
        if (self.mesh_vertices is None) != (self.mesh_triangles is None):
            raise ValueError("mesh_vertices and mesh_triangles come together")
        return self


class Detection(Struct):
    """One found instance of a template."""

    instance_id: str
    name: str
    world_from_object: Pose  # type: ignore[valid-type]
    score: float
    fitness: float = Field(ge=0, le=1)
    rmse_m: float = Field(ge=0)
    bbox_min_m: Vector3  # type: ignore[valid-type]
    bbox_max_m: Vector3  # type: ignore[valid-type]


class Detections(Message):
    """Every instance found in one model of the cell."""

    schema_name = "detector.Detections/1"

    model_stamp_nanos: int = Field(default=0, ge=0, description="Stamp of the model searched")
    detections: list[Detection] = Field(default_factory=list)


class FrameStats(Message):
    """What fusion did with one frame; ``ok`` is False with a ``reason`` for a rejected frame."""

    schema_name = "fusion.FrameStats/1"

    sequence: int = Field(ge=0)
    ok: bool
    reason: str = ""
    world_from_camera: Pose | None = None  # type: ignore[valid-type]
    path: str = Field(default="", description="Which alignment path was taken (prior, ransac, ...)")
    fitness: float = 0.0
    inlier_rmse_m: float = 0.0
    iterations: int = 0
    condition_number: float = 0.0
    points_in: int = 0
    points_registered: int = 0
    model_points: int = 0
    duration_ms: float = 0.0
