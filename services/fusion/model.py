"""The cell model: one bounded, duplicate-free coloured cloud with normals, in the world frame."""

from __future__ import annotations

import numpy as np

from telepick.messages import CameraIntrinsics

from .cloud import Cloud, transform_points
from .dedup import GrowingIndex, first_of_close_pairs
from .voxelize import voxel_down_sample

__all__ = ["Model"]


class Model:
    """Points added frame by frame; a new point closer than ``dedup_radius_m`` to one kept is dropped.

    The spacing bounds the model to the seen surface area over the radius squared; past
    ``max_points`` it is thinned to a coarser spacing, so memory stays bounded on any scan.
    Points live in buffers grown by half when full (no copy of the model per frame) and are
    searched through a :class:`~telepick.fusion.dedup.GrowingIndex` kept across frames.
    ``version`` changes whenever points are added; ``generation`` whenever points were removed
    or moved (reset, thinning), which invalidates anything derived from the model.
    """

    def __init__(self, *, dedup_radius_m: float, max_points: int) -> None:
        self.dedup_radius_m = dedup_radius_m
        self.max_points = max_points
        self.spacing_m = dedup_radius_m
        self.generation = 0
        self._index = GrowingIndex()
        self.reset()

    # Public interface -----------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything."""
        self._allocate(0)
        self.spacing_m = self.dedup_radius_m
        self.version = 0
        self.generation += 1
        self._index.reset()

    def __len__(self) -> int:
        return self._n

    @property
    def points(self) -> np.ndarray:
        """(N, 3) float64 world points (a view: copy before keeping it across merges)."""
        return self._points[: self._n]

    @property
    def colours(self) -> np.ndarray:
        """(N, 3) uint8."""
        return self._colours[: self._n]

    @property
    def normals(self) -> np.ndarray:
        """(N, 3) float32 unit normals (zero where unknown)."""
        return self._normals[: self._n]

    def novel(self, points: np.ndarray) -> np.ndarray:
        """Mask of ``points`` (world) with no model point closer than the spacing."""
        return ~self._index.close_to(self.points, points, self.spacing_m)

    def append(self, cloud_in_world: Cloud) -> int:
        """Add points known to duplicate nothing (see :meth:`novel`, within-frame pairs removed)."""
        n = len(cloud_in_world)
        if n == 0:
            return 0
        colours = cloud_in_world.colours if cloud_in_world.colours is not None else np.full((n, 3), 128, np.uint8)
        normals = cloud_in_world.normals if cloud_in_world.normals is not None else np.zeros((n, 3))
        self._reserve(self._n + n)
        end = self._n + n
        self._points[self._n : end] = cloud_in_world.points
        self._colours[self._n : end] = colours
        self._normals[self._n : end] = normals
        self._n = end
        if self._n > self.max_points:
            self._thin()
        self.version += 1
        return n

    def merge(self, cloud_in_world: Cloud) -> int:
        """Add the points of ``cloud_in_world`` that duplicate nothing; returns how many."""
        if len(cloud_in_world) == 0:
            return 0
        keep = np.flatnonzero(self.novel(cloud_in_world.points))
        keep = keep[first_of_close_pairs(cloud_in_world.points[keep], self.spacing_m)]
        return self.append(cloud_in_world.select(keep))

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
        pad_px: float = 0.0,
    ) -> Cloud:
        """The part of the model a camera at ``world_from_camera`` could see (its frustum, grown by
        ``margin_m`` and by ``pad_px`` pixels on each side), as the registration target; normals
        oriented towards that camera."""
        points = self.points
        if len(points) == 0:
            return Cloud(points, self.colours, self.normals)
        camera_from_world = np.linalg.inv(world_from_camera)
        p = transform_points(camera_from_world, points)
        z = p[:, 2]
        zs = np.maximum(z, 1e-6)
        u = p[:, 0] / zs * intrinsics.fx + intrinsics.cx
        v = p[:, 1] / zs * intrinsics.fy + intrinsics.cy
        pad_u = margin_m / zs * intrinsics.fx + pad_px
        pad_v = margin_m / zs * intrinsics.fy + pad_px
        inside = (
            (z > max(depth_min_m - margin_m, 1e-3))
            & (z < depth_max_m + margin_m)
            & (u > -pad_u)
            & (u < intrinsics.width + pad_u)
            & (v > -pad_v)
            & (v < intrinsics.height + pad_v)
        )
        index = np.flatnonzero(inside)
        return Cloud(points[index], self.colours[index], self.normals[index], world_from_camera[:3, 3].copy())

    # Private interface ----------------------------------------------------------------------
    def _allocate(self, capacity: int) -> None:
        self._points = np.empty((capacity, 3))
        self._colours = np.empty((capacity, 3), dtype=np.uint8)
        self._normals = np.empty((capacity, 3), dtype=np.float32)
        self._n = 0

    def _reserve(self, size: int) -> None:
        capacity = len(self._points)
        if size <= capacity:
            return
        capacity = max(size, int(capacity * 1.5), 65536)
        n = self._n
        old = (self._points[:n], self._colours[:n], self._normals[:n])
        self._allocate(capacity)
        self._points[:n], self._colours[:n], self._normals[:n] = old
        self._n = n

    def _thin(self) -> None:
        cloud = Cloud(self.points.copy(), self.colours.copy(), self.normals.astype(np.float64))
        while len(cloud) > self.max_points:
            self.spacing_m *= 1.5
            cloud = voxel_down_sample(cloud, self.spacing_m)
        self._allocate(len(cloud))
        self._n = len(cloud)
        self._points[:] = cloud.points
        self._colours[:] = cloud.colours if cloud.colours is not None else 128
        self._normals[:] = cloud.normals if cloud.normals is not None else 0.0
        self.generation += 1
        self._index.reset()
