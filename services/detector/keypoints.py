"""Harris-3D keypoints from the normals' covariance (Sipiran & Bustos 2011, as PCL's HARRIS).

For each point the (uncentred) covariance of the unit normals in its neighbourhood,
``C = mean(n n^T)``, is rank one on a plane, rank two on an edge or a cylinder and full rank at a
corner. The response ``det(C) - k trace(C)^2`` is therefore highest at corners. Keypoints are
the points whose response is above a threshold and the largest within ``nms_radius_m``
(non-maximum suppression). Batched over points: one kNN query and closed-form 3x3 algebra.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["harris3d", "harris_response", "iss_keypoints", "radius_neighbours"]


def radius_neighbours(
    tree: cKDTree, queries: np.ndarray, radius_m: float, *, max_neighbours: int = 0, workers: int = -1
) -> tuple[np.ndarray, np.ndarray]:
    """Every tree point within ``radius_m`` of each query, flat: ``(owner, index)`` int arrays.

    ``owner[i]`` is the query that ``index[i]`` belongs to. ``max_neighbours > 0`` keeps the
    nearest that many per query (a kNN query bounded by the radius), which bounds the cost.
    ``workers``: the query's threads (-1: every core).
    """
    if max_neighbours > 0:
        k = min(max_neighbours, tree.n)
        _, index = tree.query(queries, k=k, distance_upper_bound=radius_m, workers=workers)
        index = index.reshape(len(queries), k)
        owner = np.repeat(np.arange(len(queries)), k).reshape(len(queries), k)
        valid = index < tree.n
        return owner[valid], index[valid]
    lists = tree.query_ball_point(queries, radius_m, workers=workers, return_sorted=False)
    lengths = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
    if lengths.sum() == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    index = np.concatenate([np.asarray(x, dtype=np.int64) for x in lists if x])
    owner = np.repeat(np.arange(len(queries)), lengths)
    return owner, index


def harris_response(normals: np.ndarray, index: np.ndarray, valid: np.ndarray, *, k: float = 0.04) -> np.ndarray:
    """``det(C) - k trace(C)^2`` per point, ``C`` the mean ``n n^T`` of its valid neighbours.

    ``index`` (N, m) are neighbour indices and ``valid`` (N, m) says which are real.
    """
    w = valid.astype(np.float64)
    count = np.maximum(w.sum(axis=1), 1.0)
    nx, ny, nz = (normals[:, a][index] * w for a in range(3))
    mx, my, mz = (normals[:, a][index] for a in range(3))
    xx = np.einsum("ij,ij->i", nx, mx) / count
    yy = np.einsum("ij,ij->i", ny, my) / count
    zz = np.einsum("ij,ij->i", nz, mz) / count
    xy = np.einsum("ij,ij->i", nx, my) / count
    xz = np.einsum("ij,ij->i", nx, mz) / count
    yz = np.einsum("ij,ij->i", ny, mz) / count
    det = xx * (yy * zz - yz * yz) - xy * (xy * zz - yz * xz) + xz * (xy * yz - yy * xz)
    trace = xx + yy + zz
    return det - k * trace * trace


def harris3d(
    points: np.ndarray,
    normals: np.ndarray,
    *,
    radius_m: float,
    nms_radius_m: float,
    threshold: float = 1e-4,
    max_neighbours: int = 48,
    tree: cKDTree | None = None,
    return_response: bool = False,
    workers: int = -1,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Indices of the Harris-3D keypoints (strongest first), optionally with every response.

    ``threshold`` is on ``det(C)`` above the planar floor ``-k`` (a corner of three orthogonal
    faces reaches 1/27); the neighbourhood is at most ``max_neighbours`` within ``radius_m``.
    ``workers``: the k-d tree queries' threads (-1: every core).
    """
    tree = tree or cKDTree(points)
    m = min(max_neighbours, len(points))
    _, index = tree.query(points, k=m, distance_upper_bound=radius_m, workers=workers)
    index = index.reshape(len(points), m)
    valid = index < len(points)
    index = np.where(valid, index, np.arange(len(points))[:, None])
    response = harris_response(normals, index, valid) + 0.04  # 0 on planes and edges
    # Non-maximum suppression: a keypoint beats every neighbour within nms_radius_m.
    _, nms_index = tree.query(points, k=m, distance_upper_bound=nms_radius_m, workers=workers)
    nms_index = nms_index.reshape(len(points), m)
    nms_valid = nms_index < len(points)
    padded = np.r_[response, -np.inf]
    neighbour_best = np.max(np.where(nms_valid, padded[np.minimum(nms_index, len(points))], -np.inf), axis=1)
    # Ties (flat response) go to the lower index, so exactly one point of a plateau survives.
    order = np.arange(len(points))
    tie_loser = np.any(
        nms_valid & (padded[np.minimum(nms_index, len(points))] == response[:, None]) & (nms_index < order[:, None]),
        axis=1,
    )
    keep = (response > threshold) & (response >= neighbour_best) & ~tie_loser
    found = np.flatnonzero(keep)
    found = found[np.argsort(-response[found], kind="stable")]
    return (found, response) if return_response else found


def iss_keypoints(points: np.ndarray, *, salient_radius_m: float, non_max_radius_m: float) -> np.ndarray:
    """Open3D's ISS keypoints (Zhong 2009), only to compare counts with Harris-3D (Table 1)."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    found = o3d.geometry.keypoint.compute_iss_keypoints(
        cloud, salient_radius=salient_radius_m, non_max_radius=non_max_radius_m, min_neighbors=5
    )
    return np.asarray(found.points)
