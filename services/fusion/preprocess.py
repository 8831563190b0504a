"""From an RGB-D frame to a clean cloud: back-projection, pass-through box, radius outlier removal."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree

from telepick.messages import RGBDFrame

from .cloud import Cloud

__all__ = [
    "FrameError",
    "check_frame",
    "pass_through",
    "points_from_rgbd",
    "query_workers",
    "radius_outlier_mask",
    "radius_outlier_removal",
]


def query_workers(n: int, most: int = -1) -> int:
    """Threads for a k-d tree query of ``n`` points: scipy starts Python threads per call, which
    costs more than it saves below some tens of thousands of points. ``most``: at most this
    many (-1: every core)."""
    return most if n >= 30000 else 1


class FrameError(ValueError):
    """A frame that cannot be fused; the message is the reason reported in FrameStats."""


def check_frame(frame: RGBDFrame, *, expected_size: tuple[int, int] | None = None) -> None:
    """Raise FrameError if the frame is empty, of the wrong size or has no usable depth."""
    height, width = frame.depth.shape
    if height == 0 or width == 0:
        raise FrameError("empty frame")
    if expected_size is not None and (width, height) != tuple(expected_size):
        raise FrameError(f"wrong size {width}x{height}, expected {expected_size[0]}x{expected_size[1]}")
    if frame.world_from_camera is not None and not np.isfinite(frame.world_from_camera).all():
        raise FrameError("pose prior is not finite")
    if not np.any(frame.depth):
        raise FrameError("no valid depth (all zero)")


@lru_cache(maxsize=8)
def _rays(width: int, height: int, fx: float, fy: float, cx: float, cy: float, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel ``(u - cx) / fx`` and ``(v - cy) / fy`` of the strided grid, flattened (cached)."""
    u = np.arange(0, width, stride, dtype=np.float64)
    v = np.arange(0, height, stride, dtype=np.float64)
    x = np.broadcast_to((u - cx) / fx, (len(v), len(u))).ravel()
    y = np.broadcast_to(((v - cy) / fy)[:, None], (len(v), len(u))).ravel()
    x.setflags(write=False)
    y.setflags(write=False)
    return x, y


def points_from_rgbd(
    frame: RGBDFrame, *, depth_min_m: float, depth_max_m: float, pixel_stride: int = 1
) -> Cloud:
    """Back-project valid depth pixels to camera-frame points with their colours.

    Pixels with depth 0, outside ``[depth_min_m, depth_max_m]`` or not finite are dropped.
    ``pixel_stride`` > 1 takes every k-th row and column (a cheap first reduction). The
    per-pixel rays are cached per camera, so a frame costs one multiply per coordinate.
    """
    k = frame.intrinsics
    depth = frame.depth[::pixel_stride, ::pixel_stride]
    height, width = frame.depth.shape
    rx, ry = _rays(width, height, k.fx, k.fy, k.cx, k.cy, pixel_stride)
    z = depth.reshape(-1) * (1.0 / frame.depth_scale)
    valid = np.flatnonzero((z >= depth_min_m) & (z <= depth_max_m))  # NaN fails both tests
    z = z[valid]
    points = np.empty((len(z), 3))
    np.multiply(rx[valid], z, out=points[:, 0])
    np.multiply(ry[valid], z, out=points[:, 1])
    points[:, 2] = z
    colour = frame.colour[::pixel_stride, ::pixel_stride].reshape(-1, 3)
    return Cloud(points, colour[valid], None, np.zeros(3))


def pass_through(cloud: Cloud, box_min: np.ndarray, box_max: np.ndarray) -> Cloud:
    """Keep the points inside the axis-aligned box ``[box_min, box_max]`` (the workspace)."""
    p = cloud.points
    inside = np.all((p >= box_min) & (p <= box_max), axis=1)
    return cloud if inside.all() else cloud.select(inside)


def radius_outlier_mask(
    tree: cKDTree, points: np.ndarray, *, radius_m: float, min_neighbours: int
) -> np.ndarray:
    """True for each of ``points`` (members of the cloud ``tree`` holds) with at least
    ``min_neighbours`` other cloud points within ``radius_m``.

    Asked as "is the (min_neighbours + 1)-th nearest point, the point itself included, within
    the radius": one bounded k-nearest query, much cheaper than counting whole balls. Only the
    points asked about are queried, so a frame can test just the points it is about to add.
    """
    if min_neighbours <= 0 or len(points) == 0:
        return np.ones(len(points), dtype=bool)
    if tree.n <= min_neighbours:
        return np.zeros(len(points), dtype=bool)
    distance, _ = tree.query(
        points, k=[min_neighbours + 1], distance_upper_bound=radius_m, workers=query_workers(len(points))
    )
    return np.isfinite(distance[:, 0])


def radius_outlier_removal(cloud: Cloud, *, radius_m: float, min_neighbours: int) -> Cloud:
    """Drop points with fewer than ``min_neighbours`` others within ``radius_m`` (flying pixels)."""
    if len(cloud) == 0 or min_neighbours <= 0:
        return cloud
    if len(cloud) <= min_neighbours:
        return cloud.select(np.zeros(len(cloud), dtype=bool))
    keep = radius_outlier_mask(cKDTree(cloud.points), cloud.points, radius_m=radius_m, min_neighbours=min_neighbours)
    return cloud if keep.all() else cloud.select(keep)
