"""Camera frames, point clouds and meshes."""

from __future__ import annotations

from typing import Self

import numpy as np
from pydantic import Field, model_validator

from .base import Message, Pose, Struct, array_field

__all__ = ["CameraIntrinsics", "Mesh", "PointCloud", "RGBDFrame"]

Points = array_field(np.float32, (None, 3))
Colours = array_field(np.uint8, (None, 3))


class CameraIntrinsics(Struct):
    """Pinhole intrinsics of a colour-registered depth image, in pixels."""

    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


class RGBDFrame(Message):
    """One colour + depth image pair from a camera, with an optional pose prior.

    ``frame_id`` is the camera's optical frame (x right, y down, z forward). Depth in metres is
    ``depth / depth_scale``; 0 means no measurement.
    """

    schema_name = "capture.RGBDFrame/1"

    sequence: int = Field(ge=0, description="Frame counter of this camera")
    colour: array_field(np.uint8, (None, None, 3))  # type: ignore[valid-type]
    depth: array_field(np.uint16, (None, None))  # type: ignore[valid-type]
    depth_scale: float = Field(gt=0, description="Depth units per metre (1000 = millimetres)")
    intrinsics: CameraIntrinsics
    world_from_camera: Pose | None = Field(  # type: ignore[valid-type]
        default=None, description="Pose prior, e.g. from the robot's forward kinematics"
    )

    @model_validator(mode="after")
    def _images_match_intrinsics(self) -> Self:
        size = (self.intrinsics.height, self.intrinsics.width)
        if self.colour.shape[:2] != size or self.depth.shape != size:
            raise ValueError(
                f"colour {self.colour.shape[:2]} and depth {self.depth.shape} must both be "
                f"{size} (height, width) as the intrinsics say"
            )
        return self


class PointCloud(Message):
    """Points with optional per-point colours and unit normals, in ``frame_id``."""

    schema_name = "fusion.PointCloud/1"

    points: Points  # type: ignore[valid-type]
    colours: Colours | None = None  # type: ignore[valid-type]
    normals: Points | None = None  # type: ignore[valid-type]

    @model_validator(mode="after")
    def _same_length(self) -> Self:
        n = len(self.points)
        for name in ("colours", "normals"):
            extra = getattr(self, name)
            if extra is not None and len(extra) != n:
                raise ValueError(f"{name} has {len(extra)} rows for {n} points")
        return self


class Mesh(Message):
    """A triangle mesh, in ``frame_id``."""

    schema_name = "fusion.Mesh/1"

    vertices: Points  # type: ignore[valid-type]
    triangles: array_field(np.int32, (None, 3))  # type: ignore[valid-type]
    vertex_colours: Colours | None = None  # type: ignore[valid-type]
    vertex_normals: Points | None = None  # type: ignore[valid-type]

    @model_validator(mode="after")
    def _indices_in_range(self) -> Self:
        n = len(self.vertices)
        if self.triangles.size and (self.triangles.min() < 0 or self.triangles.max() >= n):
            raise ValueError(f"triangle indices must lie in [0, {n})")
        for name in ("vertex_colours", "vertex_normals"):
            extra = getattr(self, name)
            if extra is not None and len(extra) != n:
                raise ValueError(f"{name} has {len(extra)} rows for {n} vertices")
        return self
