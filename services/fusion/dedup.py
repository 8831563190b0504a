"""Duplicate removal: a new point within a radius of the model (or of a kept new point) is dropped.

``new_point_mask`` is the whole rule on plain arrays. The model uses the same two steps with a
:class:`GrowingIndex`, a k-d tree over the model kept from frame to frame (rebuilt only when the
points added since make up a share of it, the recent ones in a small tree of their own), so a
frame costs one bounded query per new point instead of a tree built over the model every frame.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .preprocess import query_workers

__all__ = ["GrowingIndex", "close_to", "first_of_close_pairs", "near_box", "new_point_mask"]


def near_box(points: np.ndarray, box_min: np.ndarray, box_max: np.ndarray, margin_m: float) -> np.ndarray:
    """Mask of ``points`` inside the box grown by ``margin_m``."""
    return np.all((points >= box_min - margin_m) & (points <= box_max + margin_m), axis=1)


def close_to(tree: cKDTree | None, points: np.ndarray, radius_m: float) -> np.ndarray:
    """Mask of ``points`` with a point of ``tree`` closer than ``radius_m``."""
    if tree is None or tree.n == 0 or len(points) == 0:
        return np.zeros(len(points), dtype=bool)
    distance, _ = tree.query(points, distance_upper_bound=radius_m, workers=query_workers(len(points)))
    return distance < radius_m


def first_of_close_pairs(points: np.ndarray, radius_m: float) -> np.ndarray:
    """Keep mask so that no two kept points are closer than ``radius_m``: a greedy pass over the
    close pairs in index order keeps the first point of each pair."""
    keep = np.ones(len(points), dtype=bool)
    if len(points) < 2:
        return keep
    pairs = cKDTree(points).query_pairs(radius_m, output_type="ndarray")
    if len(pairs):
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
        for i, j in pairs.tolist():
            if keep[i] and keep[j]:
                keep[j] = False
    return keep


def new_point_mask(new_points: np.ndarray, model_points: np.ndarray, *, radius_m: float) -> np.ndarray:
    """Mask of the ``new_points`` to add so that no two points of the result lie closer than the radius.

    1. Drop every new point with a model point closer than ``radius_m`` (k-d tree on the model
       points near the new ones).
    2. Among the rest, a greedy pass over close pairs keeps the first of each pair.
    """
    keep = np.ones(len(new_points), dtype=bool)
    if len(new_points) == 0:
        return keep
    if len(model_points):
        low, high = new_points.min(axis=0), new_points.max(axis=0)
        nearby = model_points[near_box(model_points, low, high, radius_m)]
        if len(nearby):
            keep &= ~close_to(cKDTree(nearby), new_points, radius_m)
    rest = np.flatnonzero(keep)
    keep[rest[~first_of_close_pairs(new_points[rest], radius_m)]] = False
    return keep


class GrowingIndex:
    """Radius look-ups in a cloud that only grows (rows are appended, never moved).

    A main k-d tree covers the first ``indexed`` rows; the rows added after it live in a small
    tree rebuilt when they changed. The main tree is rebuilt once the recent rows exceed
    ``rebuild_fraction`` of it (and ``min_rebuild`` rows), so each row is indexed a bounded
    number of times over a scan. :meth:`reset` after rows were removed or moved.
    """

    def __init__(self, *, rebuild_fraction: float = 0.25, min_rebuild: int = 30000) -> None:
        self.rebuild_fraction = rebuild_fraction
        self.min_rebuild = min_rebuild
        self.reset()

    def reset(self) -> None:
        self._main: cKDTree | None = None
        self._indexed = 0
        self._recent: cKDTree | None = None
        self._recent_end = 0
        self.rebuilds = 0

    def close_to(self, cloud: np.ndarray, points: np.ndarray, radius_m: float) -> np.ndarray:
        """Mask of ``points`` with a row of ``cloud`` (this index's cloud, all rows) closer than the radius."""
        n = len(cloud)
        if n < self._indexed:
            self.reset()  # the cloud shrank: it is another cloud now
        if n - self._indexed > max(self.min_rebuild, self.rebuild_fraction * self._indexed):
            self._main = cKDTree(cloud, balanced_tree=False, compact_nodes=False)
            self._indexed, self._recent, self._recent_end = n, None, n
            self.rebuilds += 1
        if self._recent_end != n:
            recent = cloud[self._indexed :]
            self._recent = cKDTree(recent, balanced_tree=False, compact_nodes=False) if len(recent) else None
            self._recent_end = n
        near = close_to(self._main, points, radius_m)
        if self._recent is not None:
            rest = np.flatnonzero(~near)
            near[rest] = close_to(self._recent, points[rest], radius_m)
        return near
