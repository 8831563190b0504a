"""A second hypothesis generator: one object per Euclidean cluster of the scene.

The twin's parts stand apart on the table (its builder keeps >= 4 cm between footprints), so
with the table gone each object is a connected cluster of points. For a cluster and a template
the candidate poses are

    principal axes  the template's principal frame turned onto the cluster's, centroids aligned,
                    in all 24 signed axis permutations that are proper rotations
    resting faces   where the support plane is known: the template lying on each of its stable
                    faces (convex hull faces the centroid projects into), turned by several yaws,
                    its lowest point on the plane, centred on the cluster

and a batched, trimmed point-to-point ICP of the cluster onto the template (scene -> model: the
cluster is part of the model's surface, the model's unseen sides are not in the cluster) ranks
them; the best few are refined and verified like the Hough generator's poses. Everything is
batched over hypotheses: no per-point Python loops.

A cluster is not always one object (:func:`segments`): a single view can cut a concave part in
two (its near wall shades its floor), and parts a few millimetres apart join. So the generator
also tries unions of clusters that lie close and the pieces of a cluster at a finer radius.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, cKDTree

from telepick.objectdb.segment import euclidean_clusters

from .grouping import apply_poses, kabsch

__all__ = [
    "NearestGrid",
    "Segment",
    "axis_rotations",
    "batched_icp",
    "climb_on_occupancy",
    "facing_centres",
    "hull_points",
    "initial_poses",
    "rest_rotations",
    "segments",
]


class NearestGrid:
    """Approximate nearest model points, looked up in a voxel grid around the model.

    Each cell holds the model point of the nearest occupied cell (a distance transform of the
    occupied cells), so a lookup is an index computation instead of a k-d tree descent: about
    7x faster on the twin's templates. The point found is at most about two cell diagonals
    farther than the true nearest one, which the batched ICP's first, wide pairings
    (1.5-3 cm) do not notice. Queried like :class:`scipy.spatial.cKDTree` (``query`` with a
    ``distance_upper_bound``: no neighbour is distance ``inf`` and index ``len(points)``).
    """

    def __init__(self, points: np.ndarray, cell_m: float, margin_m: float) -> None:
        self.points = np.asarray(points, dtype=np.float64)
        self.cell_m = cell_m
        self.origin = self.points.min(axis=0) - margin_m  # farther out, nothing is within the margin
        self.shape = np.ceil((self.points.max(axis=0) + margin_m - self.origin) / cell_m).astype(np.int64) + 1
        cells = np.ravel_multi_index(np.floor((self.points - self.origin) / cell_m).astype(np.int64).T, self.shape)
        owner = np.full(int(np.prod(self.shape)), -1, dtype=np.int64)
        owner[cells] = np.arange(len(self.points))
        nearest = ndimage.distance_transform_edt(
            (owner < 0).reshape(self.shape), return_distances=False, return_indices=True
        )
        self.nearest = owner[np.ravel_multi_index(nearest.reshape(3, -1), self.shape)].astype(np.int32)

    def query(
        self, points: np.ndarray, distance_upper_bound: float = np.inf, workers: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(distances, indices)`` of the (approximately) nearest model points."""
        cells = np.floor((points - self.origin) / self.cell_m).astype(np.int64)
        inside = np.all((cells >= 0) & (cells < self.shape), axis=1)
        index = self.nearest[np.ravel_multi_index(np.where(inside[:, None], cells, 0).T, self.shape)]
        distance = np.linalg.norm(points - self.points[index], axis=1)
        far = ~inside | (distance > distance_upper_bound)
        return np.where(far, np.inf, distance), np.where(far, len(self.points), index)


def axis_rotations() -> np.ndarray:
    """The 24 signed permutation matrices with determinant +1 (the cube's rotations)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                out.append(m)
    return np.array(out)


def principal_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centroid, axes as columns, largest variance first, right-handed)."""
    centre = points.mean(axis=0)
    _, axes = np.linalg.eigh(np.cov((points - centre).T))
    axes = axes[:, ::-1].copy()
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    return centre, axes


def _rotation_to(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation turning unit vector ``a`` into unit vector ``b``."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1 + 1e-9:
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def rest_rotations(points: np.ndarray, *, max_faces: int = 8, min_area_share: float = 0.02) -> np.ndarray:
    """Rotations (F, 3, 3) that lay the template on its stable faces (face normal -> -z).

    Faces of the points' convex hull merged by plane; stable when the centroid projects into
    the face (a template cloud has no mass model: the centroid stands in for it); the largest
    ``max_faces`` of at least ``min_area_share`` of the hull's area.
    """
    hull = ConvexHull(points)
    centre = points.mean(axis=0)
    a, b, c = (hull.points[hull.simplices[:, i]] for i in range(3))
    n_abc = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(n_abc, axis=1)
    normals, offsets = hull.equations[:, :3], hull.equations[:, 3]
    feet = centre - (normals @ centre + offsets)[:, None] * normals
    inside = np.ones(len(a), dtype=bool)
    for p, q in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", np.cross(q - p, feet - p), n_abc) >= 0
    # Merge facets by plane (normals within ~3 deg, offsets within 2 mm).
    keys = np.c_[np.round(normals * 20), np.round(offsets / 0.002)].astype(np.int64)
    _, group = np.unique(keys, axis=0, return_inverse=True)
    group = group.ravel()
    group_area = np.bincount(group, area)
    stable = np.bincount(group, inside.astype(float)) > 0
    group_normal = np.stack([np.bincount(group, normals[:, i] * area) for i in range(3)], axis=1)
    group_normal /= np.maximum(np.linalg.norm(group_normal, axis=1, keepdims=True), 1e-12)
    chosen = np.flatnonzero(stable & (group_area >= min_area_share * area.sum()))
    chosen = chosen[np.argsort(-group_area[chosen])][:max_faces]
    down = np.array([0.0, 0.0, -1.0])
    return np.array([_rotation_to(group_normal[g], down) for g in chosen]).reshape(-1, 3, 3)


def hull_points(points: np.ndarray) -> np.ndarray:
    """The vertices of the points' convex hull (all the points where there is no hull)."""
    try:
        return points[ConvexHull(points).vertices]
    except Exception:  # flat, too few or degenerate points: no hull
        return points


def _yaw(angles: np.ndarray) -> np.ndarray:
    c, s = np.cos(angles), np.sin(angles)
    out = np.zeros((len(angles), 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1], out[:, 2, 2] = c, -s, s, c, 1.0
    return out


def facing_centres(
    rotations: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    towards: np.ndarray,
    *,
    cell_m: float,
) -> np.ndarray:
    """Per rotation ``(H, 3)``, model frame: the centroid of the template points the sensor
    sees at that rotation (``towards``: unit direction from the object to the sensor).

    Seen: facing the sensor and in front in an orthographic depth buffer of ``cell_m`` cells
    (the part is small against its distance), so the part's inner and hidden faces do not
    count. Where nothing is seen, the points' centroid.
    """
    rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    h, m = len(rotations), len(points)
    out = np.broadcast_to(points.mean(axis=0), (h, 3)).copy()
    if not h or not m:
        return out
    local = np.einsum("hji,j->hi", rotations, towards)  # the sensor's direction in each model frame
    helper = np.where(np.abs(local[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(local, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(local, e1)
    depth = -(points @ local.T)  # (M, H): nearer the sensor is smaller
    u = np.floor(points @ e1.T / cell_m).astype(np.int64)
    w = np.floor(points @ e2.T / cell_m).astype(np.int64)
    span = int(max(u.max() - u.min(), w.max() - w.min())) + 1
    key = (np.arange(h)[None, :] * span + (u - u.min())) * span + (w - w.min())
    key, depth = key.ravel(), depth.ravel()
    # One sort by cell, then depth (a fraction below 1 added to the cell's number): half a lexsort's time.
    low, high = float(depth.min()), float(depth.max())
    order = np.argsort(key + (depth - low) / (1.01 * (high - low) + 1e-12))
    first = np.r_[True, key[order][1:] != key[order][:-1]]
    group = np.cumsum(first) - 1
    front = np.empty(len(key))
    front[order] = depth[order][first][group]  # each cell's nearest depth, at every point of it
    # Within a cell's depth of its front: a tilted face spans about that much in one cell.
    seen = (depth <= front + cell_m).reshape(m, h) & (normals @ local.T > 0.1)
    count = seen.sum(axis=0)
    some = count > 0
    out[some] = (seen.T.astype(float) @ points)[some] / count[some, None]
    return out


def initial_poses(
    cluster: np.ndarray,
    template: np.ndarray,
    rests: np.ndarray,
    *,
    plane: np.ndarray | None,
    yaws: int,
    hull: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    viewpoint: np.ndarray | None = None,
    facing_cell_m: float = 0.008,
    facing: np.ndarray | None = None,
) -> np.ndarray:
    """Candidate ``scene_from_model`` poses (H, 4, 4) of a template on a cluster (module doc).

    ``hull`` (the template's convex hull vertices, :func:`hull_points`) is where the lowest
    point of a posed template is looked for: the same point as among all of them (a linear
    function's minimum over a point set lies on its hull), in far fewer products.

    With the template's ``normals`` and the sensor's ``viewpoint`` (a single view), each pose
    puts the centroid of the model's side the sensor sees (:func:`facing_centres`, in
    ``facing_cell_m`` cells; of the points ``facing``, which ``normals`` belong to, else of
    ``template``), not the model's centroid, on the
    cluster's: a single view sees only that side, and centring the whole model on it leaves
    the pose half the part's depth too near the sensor (1.5-2 cm on the twin's parts), outside
    the batched ICP's reach.
    """
    c_centre, c_axes = principal_frame(cluster)
    t_centre, t_axes = principal_frame(template)
    rotations = np.array([c_axes @ s @ t_axes.T for s in axis_rotations()])
    towards = None
    if normals is not None and viewpoint is not None and np.linalg.norm(viewpoint - c_centre) > 1e-6:
        towards = (viewpoint - c_centre) / np.linalg.norm(viewpoint - c_centre)

    def anchors(r: np.ndarray) -> np.ndarray:
        if towards is None:
            return np.broadcast_to(t_centre, (len(r), 3))
        return facing_centres(r, template if facing is None else facing, normals, towards, cell_m=facing_cell_m)

    translations = list(c_centre - np.einsum("hij,hj->hi", rotations, anchors(rotations)))
    rotations = list(rotations)
    if plane is not None and len(rests):
        up, offset = plane[:3], plane[3]
        align = _rotation_to(np.array([0.0, 0.0, 1.0]), up)
        turns = _yaw(np.arange(yaws) * 2 * np.pi / yaws)
        r = np.einsum("ij,yjk,fkl->yfil", align, turns, rests).reshape(-1, 3, 3)
        # (Along the plane's normal the lift below decides; the anchor sets the rest.)
        t0 = c_centre - np.einsum("hij,hj->hi", r, anchors(r))
        # Lowest point on the plane: the heights of the posed template along the plane normal.
        lowest = template if hull is None else hull
        heights = np.einsum("hij,mj->hmi", r, lowest) @ up  # (H, M)
        lift = heights.min(axis=1) + t0 @ up + offset
        rotations += list(r)
        translations += list(t0 - lift[:, None] * up)
    poses = np.tile(np.eye(4), (len(rotations), 1, 1))
    poses[:, :3, :3] = np.array(rotations)
    poses[:, :3, 3] = np.array(translations)
    return poses


def batched_icp(
    poses: np.ndarray,
    cluster: np.ndarray,
    tree: cKDTree,
    model: np.ndarray,
    *,
    thresholds: list[float],
    keep: list[int],
    view: Callable[[np.ndarray], np.ndarray] | None = None,
    view_from: int = 0,
    view_gap: float = 0.1,
    coarse: NearestGrid | None = None,
    coarse_from_m: float = 0.0,
    share_kept: int = 0,
    origins: list[np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Trimmed point-to-point ICP of the cluster onto the model from every pose at once.

    Iteration ``i`` pairs each cluster point with its nearest model point within
    ``thresholds[i]`` and keeps the ``keep[i]`` best hypotheses (by the share of cluster
    points paired; all that tie at the best share, up to twice that many, and past that the
    closest of them) for the next. Returns (poses, share of cluster points within the last
    threshold), best first.

    ``view`` (poses -> score, higher better), scored once at iteration ``view_from`` and
    again on the survivors, breaks the ties from then on: hypotheses within ``view_gap`` of the
    best share are ranked by it (a single view fits a flat part turned or flipped about as
    well; what the sensor saw of the model at each pose tells them apart). The ``share_kept``
    best by share stay on however the view ranks them, second and on: scored before they are
    refined and from a noisy sensor (or a viewpoint estimated from bare points), the view can
    rank a flip above the pose that fits the cluster best.

    With ``coarse`` (a :class:`NearestGrid` of ``model``), iterations pairing within
    ``coarse_from_m`` or more look the model points up there: those run every hypothesis, and
    their pairing is wide enough for its approximation; the later, tight ones use ``tree``.

    ``origins``, when given, receives the index in ``poses`` of each returned pose's start.
    """
    poses = poses.copy()
    share = np.zeros(len(poses))
    origin = np.arange(len(poses))
    score: np.ndarray | None = None
    last = len(thresholds) - 1
    for i, (threshold, count) in enumerate(zip(thresholds, keep, strict=True)):
        local = apply_poses(np.linalg.inv(poses), cluster)  # the cluster in each hypothesis' model frame
        lookup = coarse if coarse is not None and threshold >= coarse_from_m else tree
        d, idx = lookup.query(local.reshape(-1, 3), distance_upper_bound=threshold, workers=1)
        d, idx = d.reshape(len(poses), -1), idx.reshape(len(poses), -1)
        w = np.isfinite(d).astype(float)
        share = w.mean(axis=1)
        # At the wide early thresholds most starts pair every point, and a cut through those
        # ties would keep the first starts, not the closest: they all go on, up to twice the
        # count; past that (a small part: most starts tie down to a few mm) the cut goes by how
        # close the pairs lie, unpaired points counting the whole threshold.
        tied = int(np.count_nonzero(share == share.max()))
        closeness = np.where(w > 0, d, threshold).mean(axis=1) if tied > 2 * count else np.zeros(len(share))
        count = max(count, min(2 * count, tied))
        p = model[np.minimum(idx, len(model) - 1)]
        fitted = kabsch(p, np.broadcast_to(cluster, p.shape), w)
        ok = w.sum(axis=1) >= 6
        poses[ok] = fitted[ok]
        if view is not None and (i == view_from or (i == last and score is not None)):
            # Only the ties are scored (the rest rank by share; ties later, they come last).
            tie = share >= share.max() - view_gap
            score = np.full(len(poses), -np.inf) if score is None else score
            score[tie] = view(poses[tie])
        by_share = np.lexsort((closeness, -share))
        if score is None:
            order = by_share[:count]
        else:
            # Ties first (by view), then the rest by share.
            tie = share >= share.max() - view_gap
            order = np.lexsort((closeness, -share, -np.where(tie, score, -np.inf), ~tie))[:count]
            missing = [j for j in by_share[: min(share_kept, count - 1)] if j not in order]
            if missing:
                order = np.r_[order[:1], missing, order[1 : count - len(missing)]]
            score = score[order]
        poses, share, origin = poses[order], share[order], origin[order]
    if origins is not None:
        origins.append(origin)
    return poses, share


# A cluster splits into parts (not a sliver off one) when two of its pieces each hold this share.
_PIECE_SHARE = 0.2


@dataclass(frozen=True)
class Segment:
    """Working points the cluster generator tries one object on."""

    members: np.ndarray  # indices into the scene's working points
    extent: float  # their box's diagonal (a union's or piece's: its least over two boxes, see _extent)
    labels: frozenset[int]  # the clusters an instance found on it is credited to (-1: none)
    key: int  # seeds its samples


def _extent(points: np.ndarray, *, turned: bool = False) -> float:
    """Diagonal of the points' box in the scene's axes; ``turned``: the lesser of that and
    their principal axes' box (a part turned 45 degrees about the vertical fills a larger box
    in the scene's axes)."""
    extent = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    return min(extent, principal_extent(points)) if turned else extent


def principal_extent(points: np.ndarray) -> float:
    """Diagonal of the points' box in their principal axes."""
    centre, axes = principal_frame(points)
    local = (points - centre) @ axes
    return float(np.linalg.norm(local.max(axis=0) - local.min(axis=0)))


def segments(
    points: np.ndarray, labels: np.ndarray, *, merge_gap_m: float, split_radius_m: float, min_points: int
) -> list[Segment]:
    """Each Euclidean cluster (``labels``, -1: none), then the segments a part lies on where
    the clustering cut it wrongly:

    - unions of clusters that come within ``merge_gap_m`` of each other (each cluster with
      each such neighbour, and with all of them): a single view of a concave part, a channel
      or a cup, sees its near wall apart from its far side, the floor between them shaded;
    - the pieces a cluster falls into at ``split_radius_m`` (of ``min_points`` or more), when
      two or more of them hold a fifth of its points each: parts a few millimetres apart join
      at the cluster radius.

    Which segment holds one object of a template is the caller's test (its extent)."""
    out: list[Segment] = []
    count = int(labels.max()) + 1 if len(labels) else 0
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(count + 1))
    members = [order[bounds[label] : bounds[label + 1]] for label in range(count)]
    for label, m in enumerate(members):
        out.append(Segment(m, _extent(points[m], turned=True), frozenset({label}), label))

    def add(m: np.ndarray, credited: frozenset[int]) -> None:
        out.append(Segment(m, _extent(points[m], turned=True), credited, count + len(out)))

    if merge_gap_m > 0 and count > 1:
        # Adjacent clusters, on one point per cell a third of the gap across (a cluster's
        # nearest points to another are found to within that).
        labelled = np.flatnonzero(labels >= 0)
        cells = np.floor(points[labelled] / (merge_gap_m / 3)).astype(np.int64)
        _, first = np.unique(cells, axis=0, return_index=True)
        sample = labelled[first]
        pairs = cKDTree(points[sample]).query_pairs(merge_gap_m, output_type="ndarray")
        a, b = labels[sample[pairs[:, 0]]], labels[sample[pairs[:, 1]]]
        apart = a != b
        near = np.unique(np.c_[np.minimum(a, b)[apart], np.maximum(a, b)[apart]], axis=0)
        neighbours: dict[int, set[int]] = {}
        for x, y in near.tolist():
            neighbours.setdefault(x, set()).add(y)
            neighbours.setdefault(y, set()).add(x)
            add(np.r_[members[x], members[y]], frozenset({x, y}))
        stars: set[frozenset[int]] = set()
        for x in sorted(neighbours):
            group = frozenset({x} | neighbours[x])
            if len(group) > 2 and group not in stars:  # (one neighbour: that pair is in already)
                stars.add(group)
                add(np.concatenate([members[i] for i in sorted(group)]), group)
    if split_radius_m > 0:
        for label, m in enumerate(members):
            pieces = euclidean_clusters(points[m], distance_m=split_radius_m, min_points=min_points)
            sizes = np.bincount(pieces[pieces >= 0]) if len(pieces) else np.zeros(0, np.int64)
            large = np.flatnonzero(sizes >= _PIECE_SHARE * len(m))
            if len(large) < 2:
                continue  # no split into parts: at most a sliver broken off
            for piece in large:
                add(m[pieces == piece], frozenset({label, -1}))
    return out


def resting_poses(
    seeds: np.ndarray, centre: np.ndarray, lowest: np.ndarray, rests: np.ndarray, *, plane: np.ndarray, yaws: int
) -> tuple[np.ndarray, np.ndarray]:
    """The template resting on ``plane``: rotations (R, 3, 3), each of its faces ``rests`` at
    ``yaws`` turns about the plane's normal, and translations (S, R, 3) that put its ``centre``
    over each of the ``seeds`` (scene points, taken along the plane) and its ``lowest`` points
    (the hull) on the plane."""
    up, offset = plane[:3], plane[3]
    turns = _yaw(np.arange(yaws) * 2 * np.pi / yaws)
    r = np.einsum("ij,yjk,fkl->yfil", _rotation_to(np.array([0.0, 0.0, 1.0]), up), turns, rests).reshape(-1, 3, 3)
    heights = np.einsum("hij,mj->hmi", r, lowest) @ up  # (R, M): each lowest point's height
    on_plane = seeds - np.outer(seeds @ up + offset, up)
    lift = (r @ centre) @ up - heights.min(axis=1)
    return r, on_plane[:, None, :] + (np.outer(lift, up) - r @ centre)[None]


def occupancy(points: np.ndarray, cell_m: float, reach_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A grid of ``cell_m`` cells over the points, each holding 1 - (its distance to the nearest
    point's cell) / ``reach_m`` (0 from ``reach_m`` on), and its lower corner: what
    :func:`occupancy_support` looks poses up in. (Graded, so that the poses a coarse search
    sets a few mm off the true one still outrank those that straddle other parts.)"""
    from scipy.ndimage import distance_transform_edt

    low = points.min(axis=0) - reach_m - cell_m
    shape = np.ceil((points.max(axis=0) + reach_m + cell_m - low) / cell_m).astype(int) + 1
    empty = np.ones(shape, bool)
    empty[tuple(((points - low) / cell_m).astype(int).T)] = False
    return np.clip(1.0 - distance_transform_edt(empty) * (cell_m / reach_m), 0.0, None), low


def climb_on_occupancy(
    rotations: np.ndarray, translations: np.ndarray, points: np.ndarray, normals: np.ndarray | None,
    grid: tuple[np.ndarray, np.ndarray], *, up: np.ndarray, centre: np.ndarray, cell_m: float,
    turn_rad: float, shift_m: float, rounds: int, towards: np.ndarray | None = None, sample: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resting poses (``rotations`` (K, 3, 3), ``translations`` (K, 3)) each moved uphill on
    :func:`occupancy_support`: per round, the best of a turn either way about ``up`` through the
    model's ``centre`` and a shift either way along each of the plane's axes, if it gains; the
    steps halve every second round. A coarse grid of starts leaves the nearest a few mm and
    degrees off a part, where it ranks below poses that straddle two; climbed, it outranks
    them. Scored on about ``sample`` facing points. Returns the rotations, translations and their
    supports."""
    frame = _rotation_to(np.array([0.0, 0.0, 1.0]), up)
    along = frame[:, :2].T  # the plane's two axes
    rotations, translations = rotations.copy(), translations.copy()
    if 0 < sample and 2 * sample < len(points):
        # One fixed draw for every pose and move (about half of it faces the sensor): drawing
        # per rotation, as a ranking of a few rotations does, would sort all points per move.
        pick = np.random.default_rng(0).permutation(len(points))[: 2 * sample]
        points, normals = points[pick], None if normals is None else normals[pick]

    def score(r: np.ndarray, t: np.ndarray) -> np.ndarray:
        return occupancy_support(r, t[None], points, normals, grid, cell_m=cell_m, towards=towards)[0]

    best = score(rotations, translations)
    for k in range(rounds):
        step = 0.5 ** (k // 2)
        about_up = frame @ _yaw(np.array([turn_rad, -turn_rad]) * step) @ frame.T  # (2, 3, 3)
        turned = np.einsum("nij,kjl->nkil", about_up, rotations)
        held = rotations @ centre + translations  # the model's centre stays where it is
        moved_r = np.concatenate([turned, np.broadcast_to(rotations, (4, *rotations.shape))])
        moved_t = np.concatenate([
            held[None] - turned @ centre,
            translations[None] + (np.r_[along, -along] * shift_m * step)[:, None, :],
        ])  # fmt: skip
        gains = score(moved_r.reshape(-1, 3, 3), moved_t.reshape(-1, 3)).reshape(len(moved_r), -1)
        pick = gains.argmax(axis=0)
        rows = np.flatnonzero(gains[pick, np.arange(len(pick))] > best)
        rotations[rows], translations[rows] = moved_r[pick[rows], rows], moved_t[pick[rows], rows]
        best[rows] = gains[pick[rows], rows]
    return rotations, translations, best


def occupancy_support(
    rotations: np.ndarray, translations: np.ndarray, points: np.ndarray, normals: np.ndarray | None,
    grid: tuple[np.ndarray, np.ndarray], *, cell_m: float, towards: np.ndarray | None = None,
    sample: int = 0, seed: int = 0,
) -> np.ndarray:
    """For each pose (``rotations`` (R, 3, 3) with ``translations`` (..., R, 3)), the summed
    credit (:func:`occupancy`) of the model ``points`` where they land: of those whose
    ``normals`` face the unit direction ``towards`` when given (what one sensor sees), and
    ``sample`` of those per rotation when > 0. A quick, rough support to rank many poses by,
    shaped as ``translations`` without its last axis."""
    credit, low = grid
    counted = np.ones((len(rotations), len(points)), bool)
    if towards is not None and normals is not None:
        counted = np.einsum("rij,mj->rmi", rotations, normals) @ towards > 0
    chosen = np.broadcast_to(points, (len(rotations), *points.shape))
    if 0 < sample < len(points):
        # The first ``sample`` counted points of one random order, per rotation.
        rank = np.random.default_rng(seed).permutation(len(points))
        order = np.argsort(np.where(counted, rank, len(points) + rank), axis=1)[:, :sample]
        counted, chosen = np.take_along_axis(counted, order, axis=1), points[order]
    turned = np.einsum("rij,rmj->rmi", rotations, chosen)  # (R, M, 3)
    cells = np.floor((turned + translations[..., None, :] - low) / cell_m).astype(np.int64)
    inside = np.all((cells >= 0) & (cells < credit.shape), axis=-1) & counted
    support = np.zeros(inside.shape)
    support[inside] = credit[tuple(cells[inside].T)]
    return support.sum(axis=-1)
