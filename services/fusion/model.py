"""The cell model: one bounded, duplicate-free coloured cloud with normals, in the world frame."""

from __future__ import annotations

import numpy as np

from telepick.messages import CameraIntrinsics

from .cloud import Cloud, transform_points
from .dedup import new_point_mask
from .voxelize import voxel_down_sample

__all__ = ["Model"]


class Model:
    """Points added frame by frame; a new point closer than ``dedup_radius_m`` to one kept is dropped.

    The spacing bounds the model to the seen surface area over the radius squared; past
    ``max_points`` it is thinned to a coarser spacing, so memory stays bounded on any scan.
    """

    def __init__(self, *, dedup_radius_m: float, max_points: int) -> None:
        self.dedup_radius_m = dedup_radius_m
        self.max_points = max_points
        self.spacing_m = dedup_radius_m
        self.reset()

    # Public interface -----------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything."""
        self.points = np.empty((0, 3))
        self.colours = np.empty((0, 3), dtype=np.uint8)
        self.normals = np.empty((0, 3))
        self.spacing_m = self.dedup_radius_m
        self.version = 0

    def __len__(self) -> int:
        return len(self.points)

    def merge(self, cloud_in_world: Cloud) -> int:
        """Add the points of ``cloud_in_world`` that duplicate nothing; returns how many."""
        if len(cloud_in_world) == 0:
            return 0
        keep = new_point_mask(cloud_in_world.points, self.points, radius_m=self.spacing_m)
        added = cloud_in_world.select(keep)
        n = len(added)
        if n == 0:
            return 0
        colours = added.colours if added.colours is not None else np.full((n, 3), 128, np.uint8)
        normals = added.normals if added.normals is not None else np.zeros((n, 3))
        self.points = np.concatenate([self.points, added.points])
        self.colours = np.concatenate([self.colours, colours])
        self.normals = np.concatenate([self.normals, normals])
        if len(self.points) > self.max_points:
            self._thin()
        self.version += 1
        return n

    def cloud(self) -> Cloud:
        """The whole model."""
        return Cloud(self.points, self.colours, self.normals)

    def visible(
        self,
        world_from_camera: np.ndarray,
        intrinsics: CameraIntrinsics,
        *,
        depth_min_m: float,
        depth_max_m: float,
        margin_m: float,
    ) -> Cloud:
        """The part of the model a camera at ``world_from_camera`` could see (its frustum, grown by
        ``margin_m``), as the registration target; normals oriented towards that camera."""
        if len(self.points) == 0:
            return Cloud(self.points, self.colours, self.normals)
        camera_from_world = np.linalg.inv(world_from_camera)
        p = transform_points(camera_from_world, self.points)
        z = p[:, 2]
        zs = np.maximum(z, 1e-6)
        u = p[:, 0] / zs * intrinsics.fx + intrinsics.cx
        v = p[:, 1] / zs * intrinsics.fy + intrinsics.cy
        pad_u = margin_m / zs * intrinsics.fx
        pad_v = margin_m / zs * intrinsics.fy
        inside = (
            (z > max(depth_min_m - margin_m, 1e-3))
            & (z < depth_max_m + margin_m)
            & (u > -pad_u)
            & (u < intrinsics.width + pad_u)
            & (v > -pad_v)
            & (v < intrinsics.height + pad_v)
        )
        return Cloud(self.points[inside], self.colours[inside], self.normals[inside], world_from_camera[:3, 3].copy())

    # Private interface ----------------------------------------------------------------------
    def _thin(self) -> None:
        while len(self.points) > self.max_points:
            self.spacing_m *= 1.5
            down = voxel_down_sample(self.cloud(), self.spacing_m)
            self.points, self.normals = down.points, down.normals
            self.colours = down.colours if down.colours is not None else self.colours[: len(down)]
