"""Where the sensor of a single-view scene stood, from the scene alone.

Three cues, cheapest first:

1. A cloud in its sensor's frame (depth back-projected, BOP-style) has the sensor at the origin:
   the origin sees the front of (nearly) every normal and lies outside the points' bounds.
2. Every point faces the sensor, ``n . (c - p) > 0``: a linear programme gives the feasible
   point closest to the scene (exact where estimated normals graze the outlines, and None
   for a fused scan, which no one point sees the front of).
3. On flat faces with exact normals that region is a wide cone and its tip lands just above
   the objects; the sensor, though, saw one depth layer: from the true position no point lies
   behind another's surface, and from a wrong one the table near each object shows through
   it (or the shadows behind the objects open up as holes). A search over positions in the
   cone for the fewest such conflicts refines the tip.

Bare points (no normals in the file) have normals of unknown sign: :func:`bare_viewpoint` turns
them towards each candidate position and searches the same conflicts over the half space above
the support plane.

These cues land within a few, up to 20, degrees as seen from the parts. A depth image
back-projected (a depth camera's cloud, before any resampling) holds the exact answer:
each point lies on its pixel's ray, and from the sensor's centre any two points are a whole
number of pixels apart. :func:`lattice_viewpoint` fits the pinhole to that from such an
estimate, to a fraction of a millimetre.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np

from .config import DetectionConfig

__all__ = [
    "LatticeFit", "bare_viewpoint", "camera_frame_viewpoint", "fit_lattice", "lattice_viewpoint", "lp_viewpoint",
    "plane_axes", "single_viewpoint", "view_conflicts",
]  # fmt: skip

_DEFAULTS = DetectionConfig.model_fields
# Conflicts (per point) below which the start sees one depth layer and is kept unsearched: the
# bench's estimated-normal views score 2-3 % there, flat exact-normal views 40 % and more.
_ONE_LAYER = 0.05
# The same for bare points (normals turned towards each candidate, so none faces away): ray-cast
# single views of foreign meshes and of the tests' boxes score 0.1-0.3 % at their best position
# (6000 points; their sensor frame's origin 0.3-0.7 %), fused scans 1.6-4 %.
_BARE_ONE_LAYER = 0.01


def _unit_normals(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    length = np.linalg.norm(normals, axis=1)
    ok = length > 1e-6
    return points[ok], normals[ok] / length[ok, None]


def _origin_amid(points: np.ndarray) -> bool:
    """Whether the origin lies inside the points' bounds: a world frame with its origin in the
    scene, never a sensor's frame."""
    return bool(np.all((points.min(axis=0) < 0) & (points.max(axis=0) > 0)))


def camera_frame_viewpoint(points: np.ndarray, normals: np.ndarray, *, min_facing: float = 0.98) -> bool:
    """Whether the origin is the sensor: outside the points' bounds, in front of their normals."""
    if _origin_amid(points):
        return False
    towards = -points / np.maximum(np.linalg.norm(points, axis=1), 1e-9)[:, None]
    # A little slack: averaged normals at outlines and noisy ones may lean slightly away.
    return float(np.mean(np.einsum("ij,ij->i", normals, towards) > -0.05)) >= min_facing


def lp_viewpoint(points: np.ndarray, normals: np.ndarray) -> np.ndarray | None:
    """The point facing every normal's front closest to the scene along their mean, or None."""
    from scipy.optimize import linprog

    mean = normals.mean(axis=0)
    if np.linalg.norm(mean) < 0.2:
        return None  # seen from all around
    mean /= np.linalg.norm(mean)
    centre = points.mean(axis=0)
    local = points - centre
    result = linprog(
        mean, A_ub=-normals, b_ub=-np.einsum("ij,ij->i", normals, local),
        bounds=[(-5.0, 5.0)] * 3, method="highs",
    )  # fmt: skip
    if result.status != 0 or result.x is None:
        return None
    viewpoint = np.asarray(result.x)
    if np.linalg.norm(viewpoint) > 4.9 or viewpoint @ mean <= 0:
        return None  # unbounded along a direction: not one sensor
    return viewpoint + centre


def plane_axes(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit directions square to the unit ``axis`` and to each other: a frame on the plane
    it is the normal of."""
    other = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(axis, other)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(axis, e1)


def _bins(x: np.ndarray, y: np.ndarray, size: float) -> tuple[np.ndarray, int, int]:
    ix = np.floor((x - x.min()) / size).astype(np.int64)
    iy = np.floor((y - y.min()) / size).astype(np.int64)
    height = int(iy.max()) + 1
    return ix * height + iy, int(ix.max()) + 1, height


def view_conflicts(
    points: np.ndarray, normals: np.ndarray, centre: np.ndarray, viewpoint: np.ndarray, spacing_m: float
) -> float:
    """How far the points are from one depth layer seen from ``viewpoint`` (0: a perfect view).

    Counted: points behind the tangent plane of the nearest point in their small image bin by
    more than ``spacing_m`` (hidden from there, yet seen), holes inside the image in bins of
    twice the spacing (weighted as the points they would hold), points facing away.
    """
    offsets = points - viewpoint
    ranges = np.linalg.norm(offsets, axis=1)
    rays = offsets / np.maximum(ranges, 1e-12)[:, None]
    axis = centre - viewpoint
    axis /= np.linalg.norm(axis)
    along = rays @ axis
    ahead = along > 0.2  # within ~78 degrees of the view axis
    if np.count_nonzero(ahead) < 10:
        return float(len(points)) * 10
    away = np.count_nonzero(np.einsum("ij,ij->i", normals, rays) > 0.05)
    e1, e2 = plane_axes(axis)
    rays, ranges, pts, nrm, along_ = rays[ahead], ranges[ahead], points[ahead], normals[ahead], along[ahead]
    x, y = (rays @ e1) / along_, (rays @ e2) / along_  # the image plane at unit depth
    depth = float(np.median(ranges * along_))
    cell, width, height = _bins(x, y, 0.75 * spacing_m / depth)
    if width * height > 8_000_000:
        return float(len(points)) * 10
    order = np.lexsort((ranges, cell))
    first = np.r_[True, cell[order][1:] != cell[order][:-1]]
    front = np.empty(width * height, np.int64)
    front[cell[order][first]] = order[first]
    f = front[cell]
    # Depth of the front point's tangent plane along each ray (steep planes: clamped).
    slope = np.einsum("ij,ij->i", nrm[f], rays)
    plane = np.einsum("ij,ij->i", nrm[f], pts[f] - viewpoint) / np.minimum(slope, -0.2)
    plane = np.where(slope < -0.2, plane, ranges[f])
    hidden = np.count_nonzero(ranges > np.maximum(plane, ranges[f]) + 2.5 * spacing_m)
    cell2, width2, height2 = _bins(x, y, 2.0 * spacing_m / depth)
    occupied = np.zeros(width2 * height2, dtype=bool)
    occupied[cell2] = True
    occupied = occupied.reshape(width2, height2)
    inside = np.maximum.accumulate(occupied, 0) & np.maximum.accumulate(occupied[::-1], 0)[::-1]
    inside &= np.maximum.accumulate(occupied, 1) & np.maximum.accumulate(occupied[:, ::-1], 1)[:, ::-1]
    holes = np.count_nonzero(inside & ~occupied) * len(ranges) / max(np.count_nonzero(occupied), 1)
    return float(hidden + holes + away + 10 * (len(points) - len(ranges)))


def _directions(count: int) -> np.ndarray:
    """Nearly uniform unit vectors (a Fibonacci sphere)."""
    i = np.arange(count) + 0.5
    z = 1 - 2 * i / count
    phi = np.pi * (1 + 5**0.5) * i
    s = np.sqrt(1 - z**2)
    return np.c_[s * np.cos(phi), s * np.sin(phi), z]


def _spacing(points: np.ndarray) -> float:
    """About the points' mean spacing (random neighbours lie closer than a grid's)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(points).query(points[: min(len(points), 500)], k=2)
    return 2 * float(np.median(d[:, 1]))


def _unit(az: float, el: float) -> np.ndarray:
    return np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])


def _compass(cost: Callable[[np.ndarray], float], u: np.ndarray, best: float) -> tuple[np.ndarray, float]:
    """From direction ``u``, azimuth/elevation steps of 4 degrees halved down to 0.5."""
    p = np.array([np.arctan2(u[1], u[0]), np.arcsin(np.clip(u[2], -1, 1))])
    step = np.radians(4.0)
    while step > np.radians(0.5):
        for q in (p + [step, 0], p - [step, 0], p + [0, step], p - [0, step]):
            value = cost(_unit(*q))
            if value < best:
                p, best = q, value
                break
        else:
            step /= 2
    return _unit(*p), best


def _costs(cost: Callable[[np.ndarray], float], positions: list[np.ndarray] | np.ndarray, workers: int) -> np.ndarray:
    """``cost`` at each position, on ``workers`` threads: the conflicts' array work lets go of
    the GIL (a view's 71 directions: 1.55x on two), and each position's is its own."""
    if workers <= 1 or len(positions) < 2:
        return np.array([cost(at) for at in positions])
    with ThreadPoolExecutor(workers) as pool:
        return np.array(list(pool.map(cost, positions)))


def _nearest_range(
    cost: Callable[[np.ndarray], float], centre: np.ndarray, u: np.ndarray, near: float, far: float, count: int,
    workers: int = 1,
) -> np.ndarray:
    """Moving in, the conflicts rise steeply once past the sensor, while moving out they only
    level off: the nearest range whose conflicts are near the least."""
    ranges = np.geomspace(near, far, 12)
    values = _costs(cost, [centre + r * u for r in ranges], workers)
    ok = values <= 1.5 * values.min() + 0.002 * count
    return centre + ranges[int(np.argmax(ok))] * u


def refine_viewpoint(
    points: np.ndarray, normals: np.ndarray, start: np.ndarray, *, directions: int = 300, workers: int = 1
) -> np.ndarray:
    """The position seeing the points as one depth layer (fewest :func:`view_conflicts`).

    Direction first, from afar (there occlusion still fixes the direction, and a far view is
    nearly orthographic, so range matters little): a coarse search over the normals' cone near
    ``start``, then a compass search. Range last (:func:`_nearest_range`). ``workers``: the
    threads the coarse search's and the range's positions are scored on (:func:`_costs`).
    """
    centre = points.mean(axis=0)
    spacing = _spacing(points)
    near = max(float(np.linalg.norm(start - centre)), 1e-3)
    radius = float(np.linalg.norm(points - centre, axis=1).max())
    far = max(3.0 * radius, 2 * near)
    toward = (start - centre) / near

    def cost(at: np.ndarray) -> float:
        return view_conflicts(points, normals, centre, at, spacing)

    at_start = cost(start)
    if at_start <= _ONE_LAYER * len(points):
        # The tip already sees about one layer (estimated normals graze at the outlines and
        # pin it down): spare the search.
        return start
    dirs = _directions(directions)
    dirs = dirs[dirs @ toward > np.cos(np.radians(60))]
    few = np.random.default_rng(0).choice(len(points), min(len(points), 800), replace=False)
    to = dirs[:, None, :] * far + centre - points[few][None]
    facing = np.einsum("gij,ij->gi", to, normals[few]) > -0.05 * np.linalg.norm(to, axis=2)
    dirs = np.r_[toward[None], dirs[facing.mean(axis=1) > 0.97]]
    values = _costs(cost, centre + far * dirs, workers)
    u, best = _compass(lambda v: cost(centre + far * v), dirs[int(np.argmin(values))], float(values.min()))
    if at_start <= 4 * best + 0.02 * len(points):
        # About as good as the best direction; off by far, the table shows through the objects
        # in thousands of points.
        return start
    return _nearest_range(cost, centre, u, near, far, len(points), workers)


def bare_viewpoint(
    points: np.ndarray, lines: np.ndarray, *, up: np.ndarray | None = None, directions: int = 150, workers: int = 1
) -> np.ndarray | None:
    """The sensor of a single view whose normals have no signs (a file of bare points), or None.

    ``lines``: unit normals of unknown sign. Each candidate position turns them towards itself
    and counts :func:`view_conflicts`: the origin first (a cloud in its sensor's frame), then
    directions from afar over the half space ``up`` points into (the support plane's object
    side: a sensor sees the parts standing on it), a compass search and the range as
    :func:`refine_viewpoint` does. None when even the best position sees several depth layers
    (a fused scan, seen from all around), or for fewer than 50 points. ``workers``: as
    :func:`refine_viewpoint`'s.
    """
    if len(points) < 50:
        return None
    centre = points.mean(axis=0)
    spacing = _spacing(points)

    def cost(at: np.ndarray) -> float:
        towards = np.einsum("ij,ij->i", lines, at - points) >= 0
        return view_conflicts(points, np.where(towards[:, None], lines, -lines), centre, at, spacing)

    one_layer = _BARE_ONE_LAYER * len(points)
    # A sensor frame's origin sees the parts, so it is on their side of the support: a world
    # frame's origin on the floor under the table is not one (from there every part hides
    # behind the table, and a fused scan's few conflicts passed it for a single view).
    facing = up is None or float(-centre @ up) > 0
    if facing and not _origin_amid(points) and cost(np.zeros(3)) <= one_layer:
        return np.zeros(3)
    radius = float(np.linalg.norm(points - centre, axis=1).max())
    far = 3.0 * radius
    dirs = _directions(directions)
    if up is not None:
        dirs = dirs[dirs @ up > 0.05]
    values = _costs(cost, centre + far * dirs, workers)
    u, best = _compass(lambda v: cost(centre + far * v), dirs[int(np.argmin(values))], float(values.min()))
    if best > one_layer:
        return None
    return _nearest_range(cost, centre, u, 0.3 * radius, far, len(points), workers)


def single_viewpoint(
    points: np.ndarray,
    normals: np.ndarray | None,
    sample: int,
    *,
    refine: bool = _DEFAULTS["viewpoint_refine"].default,
    refine_sample: int = _DEFAULTS["viewpoint_refine_sample"].default,
    workers: int = 1,
) -> np.ndarray | None:
    """The sensor position of a single view, from its normals (signed towards the sensor), or
    None (no normals, or a fused scan: no one point sees every normal's front); ``workers``:
    the refinement's threads (:func:`refine_viewpoint`)."""
    if normals is None or len(points) < 50:
        return None
    points, normals = _unit_normals(np.asarray(points, np.float64), np.asarray(normals, np.float64))
    if len(points) < 50:
        return None
    rng = np.random.default_rng(0)
    if camera_frame_viewpoint(points, normals):
        return np.zeros(3)
    picked = points, normals
    if sample and len(points) > sample:
        pick = rng.choice(len(points), sample, replace=False)
        picked = points[pick], normals[pick]
    start = lp_viewpoint(*picked)
    if start is None or not refine:
        return start
    if refine_sample and len(points) > refine_sample:
        pick = np.random.default_rng(1).choice(len(points), refine_sample, replace=False)
        points, normals = points[pick], normals[pick]
    return refine_viewpoint(points, normals, start, workers=workers)


# A fitted pinhole explains a depth image's points when the mean cos(2 pi offset) of its pairs'
# pixel offsets is at least this (1: all whole pixels, 0: by chance), and the fit's spread (the
# centre's standard error from the residuals) at most ``_LATTICE_SPREAD_M``. The bench's views
# score 0.95-1.0 and 0.0-0.8 mm, and are found to 0.1 mm; down-sampled to 2-3 mm or moved 0.1 mm
# sideways, 0.4-0.9 and 1.5-2.6 mm, found to 0.1-7 mm; voxels over a pixel's footprint and
# points moved 0.2 mm sideways spread 3-40 mm (up to 3 cm off); fused scans score 0.02-0.1.
_LATTICE_COHERENCE = 0.3
_LATTICE_SPREAD_M = 0.0025
_LATTICE_EVALUATIONS = 100  # per Levenberg-Marquardt run: a fit that has not converged by then finds no grid


class LatticeFit(NamedTuple):
    """A pinhole fitted to a cloud's pixel grid (:func:`fit_lattice`)."""

    centre: np.ndarray
    coherence: float  # mean cos(2 pi offset) over the pairs' pixel offsets: 1 on whole pixels
    spread_m: float  # the centre's standard error, from the residuals


def _pixel_offsets(x: np.ndarray, first: np.ndarray, second: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """Pixel offsets (u, v) from ``first`` to ``second`` points seen by the pinhole ``x``: its
    centre, a turn (rotation vector) of the starting ``camera_from_world`` rotation ``camera``
    and the log focal lengths (0: offsets on the image plane at unit depth)."""
    from scipy.spatial.transform import Rotation

    camera_from_world = Rotation.from_rotvec(x[3:6]).as_matrix() @ camera
    focal = np.exp(x[6:8])
    a, b = (first - x[:3]) @ camera_from_world.T, (second - x[:3]) @ camera_from_world.T
    return focal * (b[:, :2] / b[:, 2:] - a[:, :2] / a[:, 2:])


def lattice_viewpoint(
    points: np.ndarray, start: np.ndarray, *, pairs: int = 10000, seed: int = 0
) -> np.ndarray | None:
    """The centre of the depth camera whose image the points are, from an estimate ``start``
    (within about 20 degrees), or None where the points lie on no pixel grid seen from near it.

    Neighbouring points are a whole number of pixels apart as the camera sees them, whatever
    their depths: the pinhole (centre, orientation, focal lengths; the principal point drops out
    of offsets) is fitted by Levenberg-Marquardt to ``sin(pi * offset)`` of up to ``pairs``
    pairs of nearest neighbours in space (:func:`fit_lattice`). Accepted where the offsets end
    up near whole pixels and the centre is tight (``_LATTICE_COHERENCE``, ``_LATTICE_SPREAD_M``):
    depth noise moves points along their rays only, so the answer is exact (a cloud
    down-sampled coarsely, noisy sideways or merged from several views is not one depth image:
    None).
    """
    fit = fit_lattice(points, start, pairs=pairs, seed=seed)
    if fit is None or fit.coherence < _LATTICE_COHERENCE or not fit.spread_m <= _LATTICE_SPREAD_M:
        return None
    return fit.centre


def fit_lattice(points: np.ndarray, start: np.ndarray, *, pairs: int = 10000, seed: int = 0) -> LatticeFit | None:
    """The pinhole fitted as :func:`lattice_viewpoint` does, or None (too few points, no start).
    The camera starts looking from ``start`` at the points' centroid, its roll and focal lengths
    read off the pairs' offsets."""
    from scipy.optimize import OptimizeResult, least_squares
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    start = np.asarray(start, dtype=np.float64)
    if len(points) < 50 or start.shape != (3,) or not np.all(np.isfinite(start)):
        return None
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(points), min(len(points), pairs // 2), replace=False)
    # Unbalanced: built in a third of the time on a depth image's points, and its nearest are as exact.
    _, near = cKDTree(points, balanced_tree=False).query(points[pick], k=3)
    first, second = points[np.r_[pick, pick]], points[np.r_[near[:, 1], near[:, 2]]]
    axis = points.mean(axis=0) - start
    if np.linalg.norm(axis) < 1e-6:
        return None
    axis /= np.linalg.norm(axis)
    camera = np.array([*plane_axes(axis), axis])
    # Roll: the nearest neighbours' steps lie along the pixel rows and columns; the focal
    # lengths: one pixel is their usual step along each.
    nearest = first[: len(pick)], second[: len(pick)]
    steps = _pixel_offsets(np.r_[start, np.zeros(5)], *nearest, camera)
    roll = np.angle(np.mean(np.exp(4j * np.arctan2(steps[:, 1], steps[:, 0])))) / 4
    steps = np.abs(_pixel_offsets(np.r_[start, 0.0, 0.0, roll, 0.0, 0.0], *nearest, camera))
    across = steps[:, 0] > steps[:, 1]
    if across.all() or not across.any():
        return None
    with np.errstate(all="ignore"):
        x0 = np.r_[start, 0.0, 0.0, roll, -np.log([np.median(steps[across, 0]), np.median(steps[~across, 1])])]

        def fitted(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[OptimizeResult, float]:
            """The pinhole fitted from ``x`` to the pairs ``a``-``b``, and its coherence on them."""
            fit = least_squares(
                lambda x: np.sin(np.pi * _pixel_offsets(x, a, b, camera)).reshape(-1), x,
                method="lm", xtol=1e-12, ftol=1e-12, max_nfev=_LATTICE_EVALUATIONS,
            )  # fmt: skip
            return fit, float(np.nan_to_num(np.cos(2 * np.pi * _pixel_offsets(fit.x, a, b, camera))).mean())

        if not np.all(np.isfinite(_pixel_offsets(x0, first, second, camera))):
            return None  # points behind the start, or on one another
        # A fifth of the pairs finds the grid where there is one (the bench's views converge in
        # 6-90 evaluations; from the start, all the pairs ran one off), at a fifth of the cost
        # where there is none (a fused scan: 0.2 s, not 3); all of them then set the centre tight.
        few = max(len(pick) // 5, min(len(pick), 50))
        coarse = np.r_[:few, len(pick) : len(pick) + few]
        fit, coherence = fitted(x0, first[coarse], second[coarse])
        if coherence < _LATTICE_COHERENCE:
            return LatticeFit(fit.x[:3].copy(), coherence, np.inf)
        fit, coherence = fitted(fit.x, first, second)
        variance = float(fit.fun @ fit.fun) / max(len(fit.fun) - len(fit.x), 1)
        normal = fit.jac.T @ fit.jac
    if np.linalg.matrix_rank(normal) < len(fit.x):
        return LatticeFit(fit.x[:3].copy(), coherence, np.inf)
    spread = float(np.sqrt(variance * np.trace(np.linalg.inv(normal)[:3, :3])))
    return LatticeFit(fit.x[:3].copy(), coherence, spread)
