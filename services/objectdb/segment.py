"""A template from the operator's selection in the model of the cell.

The operator marks an object with a box (axis-aligned or oriented) or a click on it. The points
around the selection are taken, the supporting plane (the largest plane there, found by RANSAC)
and everything behind it are removed, and the rest is split into Euclidean clusters (connected
components of the ``cluster_distance_m`` neighbour graph). The object is the cluster nearest the
click, or the largest one inside the box. Everything is vectorised: the RANSAC evaluates all its
planes in one matrix product and the clustering is one sparse graph.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from telepick.errors import InputError
from telepick.messages import ObjectTemplate

__all__ = [
    "Box",
    "EmptySelectionError",
    "Segmentation",
    "euclidean_clusters",
    "fit_plane_ransac",
    "segment_selection",
    "template_from_selection",
]


class EmptySelectionError(InputError):
    """The selection holds no object points."""


@dataclass(frozen=True)
class Box:
    """An oriented box: ``world_from_box`` (4x4) places its centre and axes, ``size_m`` its sides."""

    world_from_box: np.ndarray
    size_m: np.ndarray

    @classmethod
    def from_min_max(cls, lower: np.ndarray | list[float], upper: np.ndarray | list[float]) -> Box:
        """The axis-aligned box between two corners."""
        lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
        if np.any(upper <= lower):
            raise EmptySelectionError(f"the box from {lower.tolist()} to {upper.tolist()} is empty")
        pose = np.eye(4)
        pose[:3, 3] = (lower + upper) / 2
        return cls(pose, upper - lower)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """A mask of the points inside the box."""
        local = (points - self.world_from_box[:3, 3]) @ self.world_from_box[:3, :3]
        return np.all(np.abs(local) <= np.asarray(self.size_m) / 2, axis=1)


@dataclass(frozen=True)
class Segmentation:
    """Which model points make the object, and the plane that was removed (if any)."""

    indices: np.ndarray
    plane: np.ndarray | None  # (a, b, c, d): n . x + d = 0 with |n| = 1, the object on n's side
    clusters: int


def fit_plane_ransac(
    points: np.ndarray, *, distance_m: float, iterations: int = 256, seed: int = 0, sample: int = 0
) -> tuple[np.ndarray, np.ndarray] | None:
    """The plane with the most inliers among ``iterations`` random triples: (plane, inlier mask).

    All candidate planes are scored at once (points x planes, in chunks of points); the winner
    is refitted to its inliers by least squares (smallest singular vector). ``sample`` > 0: the
    search runs on an even sample of at most that many points (a plane that holds most of them,
    a table, is found as surely), and its plane is refitted to its inliers among all of them.
    """
    if sample > 0 and len(points) > sample:
        found = fit_plane_ransac(points[:: -(-len(points) // sample)], distance_m=distance_m, iterations=iterations, seed=seed)
        return None if found is None else _refit_plane(points, found[0], distance_m)
    if len(points) < 3:
        return None
    rng = np.random.default_rng(seed)
    triples = rng.integers(0, len(points), size=(iterations, 3))
    a, b, c = points[triples[:, 0]], points[triples[:, 1]], points[triples[:, 2]]
    normals = np.cross(b - a, c - a)
    length = np.linalg.norm(normals, axis=1)
    ok = length > 1e-12
    if not ok.any():
        return None
    normals = normals[ok] / length[ok, None]
    offsets = -np.einsum("ij,ij->i", normals, a[ok])
    counts = np.zeros(len(normals), dtype=np.int64)
    for start in range(0, len(points), 20000):
        chunk = points[start : start + 20000]
        counts += (np.abs(chunk @ normals.T + offsets) < distance_m).sum(axis=0)
    best = int(np.argmax(counts))
    inliers = np.abs(points @ normals[best] + offsets[best]) < distance_m
    centre = points[inliers].mean(axis=0)
    _, _, vt = np.linalg.svd(points[inliers] - centre, full_matrices=False)
    normal = vt[-1]
    plane = np.r_[normal, -normal @ centre]
    inliers = np.abs(points @ plane[:3] + plane[3]) < distance_m
    return plane, inliers


def _refit_plane(points: np.ndarray, plane: np.ndarray, distance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """``plane`` refitted (least squares, its normal's side kept) to its inliers among ``points``."""
    inliers = np.abs(points @ plane[:3] + plane[3]) < distance_m
    if inliers.sum() >= 3:
        centre = points[inliers].mean(axis=0)
        normal = np.linalg.svd(points[inliers] - centre, full_matrices=False)[2][-1]
        if normal @ plane[:3] < 0:
            normal = -normal
        plane = np.r_[normal, -normal @ centre]
        inliers = np.abs(points @ plane[:3] + plane[3]) < distance_m
    return plane, inliers


def euclidean_clusters(points: np.ndarray, *, distance_m: float, min_points: int = 1) -> np.ndarray:
    """A cluster label per point (-1 for clusters under ``min_points``), largest cluster 0."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    pairs = cKDTree(points).query_pairs(distance_m, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(len(points),) * 2)
    _, labels = connected_components(graph, directed=False)
    counts = np.bincount(labels)
    order = np.argsort(-counts, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    out = rank[labels]
    out[counts[labels] < min_points] = -1
    return out


def segment_selection(
    points: np.ndarray,
    *,
    box: Box | None = None,
    point: np.ndarray | None = None,
    search_radius_m: float = 0.15,
    plane_distance_m: float = 0.004,
    min_plane_fraction: float = 0.15,
    cluster_distance_m: float = 0.008,
    min_object_points: int = 30,
) -> Segmentation:
    """The model points of the object the operator selected with ``box`` or ``point``.

    ``search_radius_m`` bounds the region around a clicked point. A plane is removed only when
    it holds at least ``min_plane_fraction`` of the region (so a box drawn tightly around an
    object does not lose a face of it); points behind the plane go too.
    """
    points = np.asarray(points, dtype=np.float64)
    if (box is None) == (point is None):
        raise InputError("select the object with either a box or a clicked point")
    if box is not None:
        region = np.flatnonzero(box.contains(points))
    else:
        click = np.asarray(point, dtype=float).reshape(3)
        region = np.asarray(cKDTree(points).query_ball_point(click, search_radius_m), dtype=np.int64)
    if len(region) < min_object_points:
        raise EmptySelectionError(f"the selection holds {len(region)} points, fewer than {min_object_points}")
    local = points[region]
    keep = np.ones(len(local), dtype=bool)
    plane = None
    found = fit_plane_ransac(local, distance_m=plane_distance_m)
    if found is not None and found[1].mean() >= min_plane_fraction:
        plane, inliers = found
        side = local @ plane[:3] + plane[3]
        if np.count_nonzero(side > plane_distance_m) < np.count_nonzero(side < -plane_distance_m):
            plane = -plane  # orient the plane's normal towards the object (the larger side)
            side = -side
        keep = ~inliers & (side > 0)
    remaining = region[keep]
    if len(remaining) < min_object_points:
        raise EmptySelectionError("nothing but the supporting plane in the selection")
    labels = euclidean_clusters(points[remaining], distance_m=cluster_distance_m, min_points=min_object_points)
    if np.all(labels < 0):
        raise EmptySelectionError(f"no cluster of {min_object_points} or more points in the selection")
    if point is not None:
        valid = labels >= 0
        nearest = np.argmin(np.linalg.norm(points[remaining[valid]] - click, axis=1))
        chosen = labels[valid][nearest]
    else:
        chosen = 0
    return Segmentation(remaining[labels == chosen], plane, int(labels.max()) + 1)


def template_from_selection(
    name: str,
    points: np.ndarray,
    *,
    normals: np.ndarray | None = None,
    colours: np.ndarray | None = None,
    box: Box | None = None,
    point: np.ndarray | None = None,
    material: str = "",
    colour: str = "",
    notes: str = "",
    stamp_nanos: int = 0,
    **options: float,
) -> tuple[ObjectTemplate, np.ndarray]:
    """Segment the selection and make it a template: ``(template, world_from_object)``.

    The object frame has the world's axes and its origin at the segment's centroid, so the
    detector's ``world_from_object`` for this very instance is ``world_from_object`` here.
    """
    segmentation = segment_selection(points, box=box, point=point, **options)
    index = segmentation.indices
    selected = np.asarray(points, dtype=np.float64)[index]
    centre = selected.mean(axis=0)
    world_from_object = np.eye(4)
    world_from_object[:3, 3] = centre
    try:
        template = ObjectTemplate(
            stamp_nanos=stamp_nanos,
            frame_id=name,
            name=name,
            material=material,
            colour=colour,
            notes=notes,
            points=(selected - centre).astype(np.float32),
            normals=None if normals is None else np.asarray(normals, dtype=np.float32)[index],
            colours=None if colours is None else np.asarray(colours, dtype=np.uint8)[index],
        )
    except ValueError as error:
        raise InputError(f"cannot make a template named {name!r}: {error}") from error
    return template, world_from_object
