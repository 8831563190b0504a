"""Approximate voxel down-sampling: one averaged point per occupied voxel, by hashing."""

from __future__ import annotations

import numpy as np

from .cloud import Cloud

__all__ = ["voxel_down_sample", "voxel_keys"]


def voxel_keys(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One int64 key per point naming its voxel (21 bits per axis, about +-10 km at 1 cm)."""
    # Shifted to positive first, so that truncation is the floor (one pass fewer than np.floor).
    scaled = points * (1.0 / voxel_m)
    scaled += float(1 << 20)
    cells = scaled.astype(np.int64)
    return (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]


def voxel_down_sample(cloud: Cloud, voxel_m: float) -> Cloud:
    """The centroid (and mean colour and normal) of the points in each occupied voxel.

    Approximate in the PCL sense: voxels are found by hashing, not by an octree, and the output
    order follows the sorted keys.
    """
    if len(cloud) == 0:
        return cloud
    keys = voxel_keys(cloud.points, voxel_m)
    # Runs first: consecutive points of a back-projected image row mostly share a voxel, so
    # summing each run (one linear pass) leaves several times fewer keys to sort.
    starts = np.flatnonzero(np.concatenate(([True], keys[1:] != keys[:-1])))
    run_counts = np.diff(np.append(starts, len(keys)))
    _, inverse = np.unique(keys[starts], return_inverse=True)
    n = int(inverse.max()) + 1
    weight = 1.0 / np.bincount(inverse, run_counts, minlength=n)

    def mean(values: np.ndarray) -> np.ndarray:
        runs = np.add.reduceat(values, starts, axis=0, dtype=np.float64)
        out = np.empty((n, values.shape[1]))
        for axis in range(values.shape[1]):
            out[:, axis] = np.bincount(inverse, runs[:, axis], minlength=n) * weight
        return out

    points = mean(cloud.points)
    colours = None
    if cloud.colours is not None:
        colours = np.clip(np.rint(mean(cloud.colours)), 0, 255).astype(np.uint8)
    normals = None
    if cloud.normals is not None:
        normals = mean(cloud.normals)
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        normals /= np.where(length > 0, length, 1.0)
    return Cloud(points, colours, normals, cloud.viewpoint)
