"""Template-based 6D detection: the stages composed (no bus, no files).

``Detector.prepare_template`` runs once per template (keypoints, frames, descriptors, the
Hough offsets, a small cloud for refinement and checks) and ``Detector.prepare_scene`` once per
scene; ``Detector.detect`` then runs, for each template::

    keypoints        Harris-3D plus a uniform grid in the scene; every working point of a template
    descriptors      SHOT / colour SHOT with supports sized to the template (x its diameter),
                     leaving out surfaces facing away, made independent of the frame's x axis;
                     a large template's keypoints and supports sampled as a 17 cm one's are
    correspondences  the k nearest template descriptors of each scene descriptor within the
                     squared-distance threshold (0.45) and a ratio of the best
    Hough voting     each correspondence's oriented points, swept about the normal, vote for the
                     template's reference point in a grid with bins sized to the template
    pose             per peak, the distinct poses most of its correspondences agree with
                     (Kabsch-refitted), ranked by how much of the model the scene supports
    refinement       fusion's LM-ICP of the scene points inside the instance's enlarged box onto
                     the template (scene -> model: the model's unseen sides pair with nothing);
                     a pose on a scene cluster that holds one object instead joins the second
                     generator's starts there (principal axes and resting faces, a batched ICP
                     of the cluster, the best refined on the cluster alone; also on unions of
                     close clusters and on a cluster's pieces, see clusters.segments); on a
                     cluster too large for the template (parts that touch) a third generator
                     rests the template on the support over a grid of seeds and yaws, ranks
                     the poses by a graded occupancy of the cluster, and fits the best (and
                     each turned half round) onto the scene (model -> scene), then on the
                     points they explain
    verification     enough of the model supported, tight fit, no scene points inside the model
    near-symmetries  each kept instance's poses turned by the template's near-symmetries (a
                     face flipped, a quarter turn: what a noisy view confuses) are refined and
                     verified too; the best explanation of the instance's cluster stays

and finally resolves conflicts between instances (of the same or other templates) that claim
the same scene points: the better-supported one stays (a worse one whose support lies on its
posed surface, counted in voxels, goes). Within one scene cluster (one object)
the explanations are ranked by support x how closely the cluster's points lie on the posed
model (a soft share, so the better of two near-symmetric twins wins).
"""

from __future__ import annotations

import dataclasses
import functools
import threading
from collections.abc import Callable, Hashable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree
from scipy.spatial.transform import Rotation

from telepick.errors import InputError
from telepick.fusion.cloud import Cloud, transform_points
from telepick.fusion.normals import estimate_normals, neighbours
from telepick.fusion.preprocess import query_workers
from telepick.fusion.register import ColouredICP, Scale
from telepick.fusion.voxelize import voxel_keys
from telepick.objectdb.segment import euclidean_clusters, fit_plane_ransac
from telepick.transforms import rotation_angle_deg

from .arrays import unique_ints, unique_sorted
from .clusters import (
    NearestGrid,
    Segment,
    batched_icp,
    climb_on_occupancy,
    hull_points,
    initial_poses,
    occupancy,
    occupancy_support,
    principal_extent,
    rest_rotations,
    resting_poses,
    segments,
)
from .config import DetectionConfig
from .descriptors import (
    SHOT_COLOUR_LENGTH,
    SHOT_LENGTH,
    azimuth_invariant,
    rgb_to_lab,
    shape_part,
    shot_descriptors,
)
from .grouping import (
    apply_poses,
    consensus_poses,
    grid_peaks,
    match_knn,
    normal_poses,
    normal_votes,
)
from .keypoints import harris3d
from .rayfit import MeshRays, fit_along_rays, ray_cost
from .surface import downsample, surface_normals
from .threads import blas_threads, open3d_threads, own_threads, sharing_cores
from .viewpoint import bare_viewpoint, lattice_viewpoint, plane_axes, single_viewpoint

__all__ = ["Detector", "Found", "PreparedScene", "PreparedTemplate", "grid_subsample"]


# Template costs in units of one working point's detection (see Detector.template_cost).
DETECT_FIXED = 1800.0
PREPARE_FACTOR = 0.45
ROUND_EXTRA = 3800.0

_T = TypeVar("_T")
_LOCKS = "locks"  # the key of a cache's per-key locks (see _once)
_guard = threading.Lock()


def _once(cache: dict, key: Hashable, make: Callable[[], _T]) -> _T:
    """``cache[key]``, made by the first thread that asks; one that asks meanwhile waits for it.

    A scene's and a template's caches are shared by the threads of one detection (and by
    detections on other threads, e.g. the service's shares): made twice would cost twice, and
    a pyramid filled by two threads at once would not be safe.
    """
    try:
        return cache[key]
    except KeyError:
        pass
    with _guard:
        lock = cache.setdefault(_LOCKS, {}).setdefault(key, threading.Lock())
    with lock:
        if key not in cache:
            cache[key] = make()
        return cache[key]


def _coarser(factor: float, radius_m: float, finest_m: float) -> float:
    """``factor`` x a support's radius where that is coarser than ``finest_m``, else 0: the
    grid a large template's sampling is thinned to (a small one's is left as it is)."""
    spacing = factor * radius_m
    return spacing if spacing > finest_m else 0.0


def grid_subsample(points: np.ndarray, spacing_m: float) -> np.ndarray:
    """Indices of one point per occupied cell of a ``spacing_m`` grid (the first one); cells
    named by fusion's voxel keys."""
    if spacing_m <= 0 or len(points) == 0:
        return np.arange(len(points))
    keys = voxel_keys(points, spacing_m)
    order = np.argsort(keys, kind="stable")
    _, first = unique_sorted(keys[order], return_index=True)
    return np.sort(order[first])


@dataclass(frozen=True)
class PreparedTemplate:
    """What detection needs of a template, computed once."""

    name: str
    points: np.ndarray  # (M, 3) at the working voxel, template frame
    normals: np.ndarray
    colours: np.ndarray | None
    keypoints: np.ndarray  # (K, 3)
    keypoint_normals: np.ndarray  # (K, 3)
    frames: np.ndarray  # (K, 3, 3)
    descriptors: np.ndarray  # raw (K, 1344) or (K, 352)
    reference: np.ndarray  # (3,) the point the Hough votes are for (the centroid)
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    diameter_m: float
    radius_m: float  # descriptor support
    frame_radius_m: float
    tree: cKDTree = field(repr=False)
    sparse: np.ndarray = field(repr=False)  # indices of a few hundred points, for quick checks
    rests: np.ndarray | None = field(default=None, repr=False)  # (F, 3, 3) stable faces laid down
    fine: Cloud | None = field(default=None, repr=False)  # at the refinement voxel, with normals
    cache: dict = field(default_factory=dict, repr=False, compare=False)  # its ICP target pyramid
    alternatives: np.ndarray | None = field(default=None, repr=False)  # (S, 4, 4) near-symmetries
    round_turns: np.ndarray | None = field(default=None, repr=False)  # (R, 4, 4) about a near-round axis
    # The source mesh (template frame), when there is one: single views' poses are fitted to it
    # along the sensor's rays (rayfit.py).
    mesh_vertices: np.ndarray | None = field(default=None, repr=False)
    mesh_triangles: np.ndarray | None = field(default=None, repr=False)


@dataclass(frozen=True)
class PreparedScene:
    """A scene down-sampled, with normals and keypoints; descriptors made on demand per radius."""

    points: np.ndarray
    normals: np.ndarray
    colours: np.ndarray | None
    tree: cKDTree = field(repr=False)
    keypoints: np.ndarray  # indices into points
    raw: Cloud = field(repr=False)  # the scene at the refinement resolution, table left out
    oriented: bool = True  # normals' signs known (given, or towards a viewpoint), not guessed
    harris: int = 0  # how many keypoints are Harris-3D's
    cache: dict = field(default_factory=dict, repr=False, compare=False)
    labels: np.ndarray | None = field(default=None, repr=False)  # Euclidean cluster of each point (-1: none)
    plane: np.ndarray | None = None  # the support plane (n, d), n towards the objects, when found
    viewpoint: np.ndarray | None = None  # the one sensor that saw it all (given or estimated), else None
    # Searched from bare points (bare_viewpoint) and not made exact on a depth image's pixel grid
    # (lattice_viewpoint): a few, up to 20, degrees off as seen from the parts: right for the view
    # tests, too coarse to fit along its rays.
    viewpoint_searched: bool = False
    rays: tuple | None = field(default=None, repr=False)  # (tree of unit rays, ranges) of all points from it
    # The support's noise grows as range**noise_exponent (fitted on its points, single views);
    # reference_range_m: the median range of what stands on it.
    noise_exponent: float = 0.0
    reference_range_m: float = 0.0
    noise_m: float = 0.0  # depth noise along the rays (1 sigma, robust, on the support); 0: not measured
    plane_area_m2: float = 0.0  # what the support plane's points cover (in plane_cell_m cells)

    @property
    def sensor_known(self) -> bool:
        """Seen by one sensor whose place is known (given, or exact on the pixel grid): what
        the fits along its rays need; a fused scan, or bare points whose sensor was only
        searched for, is not."""
        return self.viewpoint is not None and not self.viewpoint_searched


@dataclass(frozen=True)
class Found:
    """One detected instance."""

    name: str
    scene_from_model: np.ndarray
    score: float  # support (model points explained) x (1 - violation share) x (1 - seen-through share)
    fitness: float  # share of the model's points supported by the scene
    rmse_m: float
    inliers: int
    violation: float
    bbox_min: np.ndarray  # in the scene frame (axis-aligned box of the posed model)
    bbox_max: np.ndarray
    support: np.ndarray = field(repr=False)  # scene point indices explained by this instance
    cluster: int = -1  # the scene cluster holding it (-1: none, or one holding several objects)
    coverage: float = 0.0  # share of that cluster's points it explains
    explained: float = 0.0  # mean over that cluster's points of 1 - distance / explained_m (>= 0)
    seen: float = 0.0  # share of the model's points the sensor could see that are supported (fitness without a view)
    through: float = 0.0  # share of those points where the sensor saw past the model's surface
    viewed: bool = False  # judged by what one sensor saw (seen and through are the view's)
    lenient: bool = False  # verified by the lenient view test (a cluster no fit passed): ranks after the others
    # Voxels (overlap_cell_m) of its support's points and of its posed model's surface: a worse
    # instance whose support lies on a better one's surface is that one's. (The support's
    # indices alone miss it: two poses on one noisy surface pick different scene points.)
    support_cells: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    surface_cells: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)


def _blas(method: Callable[..., Any]) -> Callable[..., Any]:
    """Run a public step with the configured BLAS thread count (see :mod:`.threads`)."""

    @functools.wraps(method)
    def wrapped(self: Detector, *args: Any, **kwargs: Any) -> Any:
        with blas_threads(self.config.blas_threads):
            return method(self, *args, **kwargs)

    return wrapped


class Detector:
    """The detection pipeline with one set of parameters."""

    def __init__(self, config: DetectionConfig | None = None) -> None:
        self.config = config or DetectionConfig()
        c = self.config
        self._icp = ColouredICP(
            scales=[Scale(v, i) for v, i in zip(c.icp_voxels_m, c.icp_iterations, strict=True)],
            sigma=1.0,
            adaptive_sigma=False,
            correspondence_factor=1.5,
            kernel_factor=0.5,
            max_source_points=c.icp_max_points,
        )

    # Public interface -----------------------------------------------------------------------
    @_blas
    def prepare_template(
        self,
        name: str,
        points: np.ndarray,
        *,
        normals: np.ndarray | None = None,
        colours: np.ndarray | None = None,
        describe: bool = True,
        mesh: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> PreparedTemplate:
        """Keypoints, frames and descriptors of a template cloud (its own frame).

        ``describe=False`` skips keypoints and descriptors: enough to verify a pose (scale-out
        re-checks its peers' instances that way), a fraction of the cost. ``mesh``: the
        template's source mesh (vertices, triangles) in the same frame, when it has one: a single
        view's instances are then fitted to it along the sensor's rays.
        """
        c = self.config
        cloud = downsample(points, c.voxel_m, colours=colours, normals=normals)
        tree = cKDTree(cloud.points)
        centre = cloud.points.mean(axis=0)
        # Normals estimated as the scene's are (same smoothing), signed by the given ones.
        normals_ = surface_normals(
            cloud.points, tree, radius_m=c.normal_radius_m, knn=c.normal_knn, viewpoint=None, workers=c.workers
        )
        reference = cloud.normals if cloud.normals is not None else cloud.points - centre
        flip = np.einsum("ij,ij->i", normals_, reference) < 0
        normals_[flip] *= -1
        extent = cloud.points.max(axis=0) - cloud.points.min(axis=0)
        diameter = float(np.linalg.norm(extent))
        radius, frame_radius = self._radii(diameter)
        # Descriptors everywhere (a scene keypoint then always has a template one close by):
        # at every working point of a part up to 17 cm across (supports up to 3 cm), on a grid
        # as fine relative to its support on a larger one (else its preparation would grow as
        # its size to the 4th power: points and neighbours each as its square).
        spacing = max(c.template_spacing_m, _coarser(c.template_spacing_factor, radius, c.voxel_m))
        keypoints = grid_subsample(cloud.points, spacing) if describe else np.zeros(0, np.int64)
        lab = rgb_to_lab(cloud.colours) if (cloud.colours is not None and c.colour) else None
        if describe:
            descriptors, frames = self._shot(cloud.points, normals_, lab, tree, keypoints, radius, frame_radius)
        else:
            descriptors, frames = np.zeros((0, 352), np.float32), np.zeros((0, 3, 3))
        sparse = np.random.default_rng(0).permutation(len(cloud.points))[:400]
        # The refinement's target: the template at the refinement voxel, normals signed as above.
        fine = downsample(points, c.refine_voxel_m, normals=normals)
        fine_normals = surface_normals(
            fine.points, cKDTree(fine.points), radius_m=c.normal_radius_m, knn=c.normal_knn, viewpoint=None,
            workers=c.workers,
        )  # fmt: skip
        reference = fine.normals if fine.normals is not None else fine.points - centre
        fine_normals[np.einsum("ij,ij->i", fine_normals, reference) < 0] *= -1
        fine = Cloud(fine.points, None, fine_normals)
        alternatives = near_symmetries(cloud.points, tree, c.alternative_factor, c.max_alternatives) if describe else None
        rounds = round_turns(
            cloud.points, tree, c.alternative_factor, c.alternative_round_step_deg, normals=normals_
        ) if describe else None  # fmt: skip
        try:
            rests = rest_rotations(cloud.points) if c.cluster_hypotheses else None
        except Exception:  # a flat or degenerate template has no hull: principal axes only
            rests = None
        return PreparedTemplate(
            name, cloud.points, normals_, cloud.colours, cloud.points[keypoints], normals_[keypoints], frames,
            descriptors, centre, cloud.points.min(axis=0), cloud.points.max(axis=0), diameter, radius,
            frame_radius, tree, np.sort(sparse), rests, fine, alternatives=alternatives, round_turns=rounds,
            mesh_vertices=None if mesh is None else np.asarray(mesh[0], dtype=np.float32),
            mesh_triangles=None if mesh is None else np.asarray(mesh[1], dtype=np.int32),
        )  # fmt: skip

    def template_cost(self, points: np.ndarray) -> float:
        """Relative work of one template in a request (for sharing requests by cost, not count).

        Measured on the twin's parts (8 templates, 0.5-3k working points, CPU time, each
        template alone in four five-part views: the bench's scale-out scenes): detecting one
        costs about ``DETECT_FIXED + M`` (``M`` its points at the working voxel; the scene's
        descriptors apart: the refinements and verifications of a few dozen poses are most of
        it, whatever the template's size), ``ROUND_EXTRA`` more for a template round about an
        axis (its instances' turns about it and their sweep: T-LESS parts 04 and 30, the twin's
        smallest, cost 0.9-1.5 s where the others cost 0.5-0.75), and preparing it about
        ``PREPARE_FACTOR * M * (support / 2 cm)^2`` (a descriptor at every point, each over its
        support's neighbours); all are counted, as a first request pays them all (a least-squares
        fit of the three terms and a constant: 2080, 0.44 and 3850 working points' worth). Without
        the round term the two round parts were costed at half their time, and the bench's
        10-template request split 1.82x on two instances' CPU where its times allowed 1.99x (1.96x
        with it). Cheap: one down-sampling, no normals, the round axis's turns tested on the points.
        """
        points = np.asarray(points, dtype=np.float64)
        if len(points) == 0:
            return DETECT_FIXED
        c = self.config
        cloud = downsample(points, c.voxel_m)
        m = len(cloud.points)
        radius, _ = self._radii(float(np.linalg.norm(cloud.points.max(axis=0) - cloud.points.min(axis=0))))
        # The axis is tested as prepare_template tests it, without the normals that only settle its line.
        rounds = round_turns(cloud.points, cKDTree(cloud.points), c.alternative_factor, c.alternative_round_step_deg)
        return float(DETECT_FIXED + m + PREPARE_FACTOR * m * (radius / 0.02) ** 2 + (ROUND_EXTRA if len(rounds) else 0.0))

    @_blas
    def prepare_scene(
        self,
        points: np.ndarray,
        *,
        colours: np.ndarray | None = None,
        normals: np.ndarray | None = None,
        viewpoint: np.ndarray | None = None,
    ) -> PreparedScene:
        """Down-sample, drop the table, orient normals, find keypoints (Harris-3D and a grid)."""
        c = self.config
        points = np.asarray(points, dtype=np.float64)
        colours = None if colours is None else np.asarray(colours, np.uint8)
        if c.workspace_min_m is not None and c.workspace_max_m is not None:
            # A whole-cell model (fusion's): only the work surface and what stands on it.
            inside = np.all((points >= c.workspace_min_m) & (points <= c.workspace_max_m), axis=1)
            points = points[inside]
            colours = None if colours is None else colours[inside]
            normals = None if normals is None else np.asarray(normals)[inside]
        if len(points) == 0:
            raise InputError("the scene has no points" + (" inside the workspace box" if c.workspace_min_m else ""))
        raw = downsample(points, c.refine_voxel_m, colours=colours)
        cloud = downsample(points, c.voxel_m, colours=colours, normals=normals)
        everything = cloud.points  # the support too: what lies behind an object is seen past it
        seen_from = None
        if c.visibility:
            seen_from = (
                np.asarray(viewpoint, dtype=np.float64) if viewpoint is not None
                else single_viewpoint(
                    cloud.points, cloud.normals, c.viewpoint_sample,
                    refine=c.viewpoint_refine, refine_sample=c.viewpoint_refine_sample, workers=c.workers,
                )
            )  # fmt: skip
        first, first_area, exponent, noise = None, 0, 0.0, 0.0
        if c.remove_plane and len(cloud) >= 3:
            # The table (or floor) holds no object and most of the points: leave it out.
            # Then parallel layers (a fused scan's drift, a mat) that spread over a good part of it.
            total = len(cloud)
            pool = np.ones(len(cloud), dtype=bool)  # where the first plane is looked for
            retries = c.support_retries
            for _ in range(c.max_planes + c.support_retries):
                if pool.sum() < 3:
                    break
                found = fit_plane_ransac(cloud.points[pool], distance_m=c.plane_distance_m, sample=c.plane_sample)
                if found is None:
                    break
                plane, inliers = found[0], np.zeros(len(cloud), dtype=bool)
                inliers[np.flatnonzero(pool)[found[1]]] = True
                share = inliers.sum() / (pool.sum() if first is None else total)
                if first is None and share < c.min_plane_fraction:
                    break
                if first is not None and (
                    share < c.later_plane_fraction
                    or abs(plane[:3] @ first[:3]) < 0.98
                    # Only the support's own noisy layers, never a part's top face.
                    or np.abs(cloud.points[inliers] @ first[:3] + first[3]).mean() > 3 * c.plane_distance_m
                    or _area_cells(cloud.points[inliers], first, c.plane_cell_m) < c.later_plane_footprint * first_area
                ):
                    break
                if inliers.all():
                    break
                if first is None:
                    # Turned towards what stands on it; everything below it goes too.
                    plane, depth, solid = _support_face(cloud.points, plane, inliers, c)
                    signed = cloud.points @ plane[:3] + plane[3]
                    far = 3 * c.plane_distance_m
                    beyond, behind = _within_outline(
                        cloud.points[inliers], plane, cloud.points[signed > far], cloud.points[(signed < -far) & ~solid]
                    )
                    # A table's sides hang at its edge; a part under a floating face lies within it.
                    over, under = beyond > 0, behind > c.support_edge_m
                    if (
                        over.sum() < c.support_min_over * len(over)
                        or under.sum() > c.support_max_below * over.sum()
                        or _fill(cloud.points[inliers], plane, c.support_fill_cell_m) < c.support_fill
                    ):
                        # No table: a part's face (or faces lined up across parts), parts all
                        # round; or a floor seen past a small table, which the next plane is.
                        if retries == 0:
                            break
                        retries -= 1
                        pool &= ~inliers
                        continue
                    plane, signed = np.r_[plane[:3], plane[3] - depth], signed - depth  # the layer the parts stand on
                    inliers = np.abs(signed) < c.plane_distance_m
                    first = plane
                    first_area = _area_cells(cloud.points[inliers], first, c.plane_cell_m)
                    band = _support_band(signed, c)
                    signed_raw = raw.points @ plane[:3] + plane[3]
                    keep = signed > band
                    keep_raw = signed_raw > _support_band(signed_raw, c)
                    if c.thin_parts:  # parts thinner than the band, lying flat on the support
                        largest = c.later_plane_part * first_area * (c.plane_cell_m / c.thin_cell_m) ** 2
                        thin = _thin_parts(cloud.points, signed, plane, band, largest, c)
                        keep |= thin(cloud.points)
                        keep_raw |= thin(raw.points)
                else:
                    # The support's noisy top fills the cells of its layer sparsely; a flat part
                    # lying in that band fills its own, and stays.
                    lift = cloud.points @ first[:3] + first[3]
                    above = lift > np.median(lift[inliers]) + c.plane_distance_m
                    flat = _flat_parts(
                        cloud.points[inliers], cloud.points[above], first, c.plane_cell_m,
                        c.later_plane_face * (c.plane_cell_m / c.voxel_m) ** 2, c.later_plane_contrast,
                        c.later_plane_part * first_area,
                    )  # fmt: skip
                    keep = ~inliers
                    keep[inliers] = flat(cloud.points[inliers])
                    keep_raw = np.abs(raw.points @ plane[:3] + plane[3]) > c.plane_distance_m
                    keep_raw |= flat(raw.points)
                cloud, raw = cloud.select(keep), raw.select(keep_raw)
                pool = np.ones(len(cloud), dtype=bool)
        searched = False
        if c.visibility and seen_from is None and normals is None:
            seen_from = self._bare_viewpoint(everything, first)
            searched = seen_from is not None and bool(np.any(seen_from))  # (the origin: a sensor's frame)
        if c.viewpoint_lattice and viewpoint is None and seen_from is not None and np.any(seen_from):
            # A depth image's points (not the voxels': averaging moves them off their rays).
            exact = lattice_viewpoint(points, seen_from, pairs=c.viewpoint_lattice_pairs)
            if exact is not None:
                seen_from, searched = exact, False
        if seen_from is not None and first is not None:  # on the sensor's own points: voxels average noise away
            sample = points[:: max(1, len(points) // 40000)]
            residual = sample @ first[:3] + first[3]
            on = np.abs(residual) <= c.plane_distance_m
            exponent = noise_exponent(sample[on], residual[on], seen_from)
            if on.any():  # along the rays (the plane's normal sees it foreshortened), robust to parts' points
                rays = sample[on] - seen_from
                along = residual[on] * np.linalg.norm(rays, axis=1) / np.maximum(np.abs(rays @ first[:3]), 1e-9)
                noise = robust_sigma(along)
        reference_range = 0.0
        if seen_from is not None and len(cloud):
            reference_range = float(np.median(np.linalg.norm(cloud.points - seen_from, axis=1)))
        tree = cKDTree(cloud.points)
        # Normals at the working resolution; given normals (or the viewpoint) only sign them.
        normals_ = surface_normals(
            cloud.points, tree, radius_m=c.normal_radius_m, knn=c.normal_knn,
            viewpoint=seen_from if cloud.normals is None else None, workers=c.workers,
        )  # fmt: skip
        if cloud.normals is not None:
            flip = np.einsum("ij,ij->i", normals_, cloud.normals) < 0
            normals_[flip] *= -1
        harris = harris3d(
            cloud.points, normals_, radius_m=c.harris_radius_m, nms_radius_m=c.harris_nms_radius_m,
            threshold=c.harris_threshold, tree=tree, workers=c.workers,
        )  # fmt: skip
        grid = grid_subsample(cloud.points, c.scene_spacing_m) if c.scene_spacing_m > 0 else np.zeros(0, np.int64)
        keypoints = np.r_[harris, np.setdiff1d(grid, harris)].astype(np.int64)
        oriented = normals is not None or seen_from is not None
        labels = None
        if c.cluster_hypotheses:
            labels = euclidean_clusters(cloud.points, distance_m=c.cluster_radius_m, min_points=c.cluster_min_points)
        plane = first
        rays = None
        if seen_from is not None and len(everything):
            offsets = everything - seen_from
            ranges = np.linalg.norm(offsets, axis=1)
            rays = (cKDTree(offsets / np.maximum(ranges, 1e-9)[:, None]), ranges)
        return PreparedScene(
            cloud.points, normals_, cloud.colours, tree, keypoints, raw, oriented, len(harris),
            labels=labels, plane=plane, viewpoint=seen_from, viewpoint_searched=searched, rays=rays,
            noise_exponent=exponent, reference_range_m=reference_range, noise_m=noise,
            plane_area_m2=first_area * c.plane_cell_m**2,
        )  # fmt: skip

    def _bare_viewpoint(self, points: np.ndarray, plane: np.ndarray | None) -> np.ndarray | None:
        """The sensor of a scene given as bare points (no normals): :func:`bare_viewpoint` on a
        sample of the working points (the support too) with their normals' lines, above the
        support plane when one was found."""
        c = self.config
        pick = np.arange(len(points))
        if c.viewpoint_refine_sample and len(points) > c.viewpoint_refine_sample:
            pick = np.random.default_rng(1).choice(len(points), c.viewpoint_refine_sample, replace=False)
        index = neighbours(cKDTree(points), points[pick], k=c.normal_knn, radius_m=c.normal_radius_m, workers=c.workers)
        lines = estimate_normals(points, index, centres=points[pick])
        return bare_viewpoint(points[pick], lines, up=None if plane is None else plane[:3], workers=c.workers)

    @_blas
    def detect(self, scene: PreparedScene, templates: list[PreparedTemplate]) -> list[Found]:
        """Every verified instance of the templates in the scene, best first."""
        return self.resolve(self.candidates(scene, templates))

    @_blas
    def candidates(self, scene: PreparedScene, templates: list[PreparedTemplate]) -> list[Found]:
        """Each template's verified instances, in template order, before conflicts between
        templates are resolved (a scale-out share: ``resolve`` of the shares' concatenation in
        the request's template order equals :meth:`detect`).

        With ``workers`` > 1 the templates run on that many threads (their k-d tree queries and
        large array operations let go of the GIL); the result is the same as on one thread:
        merged in template order, each generator seeded as on one thread, shared caches made
        once (see :func:`_once`)."""
        workers = min(self.config.workers, len(templates))
        if workers <= 1:
            out: list[Found] = []
            for template in templates:
                out.extend(self.detect_template(scene, template))
            return out
        return self._threaded_candidates(scene, templates, workers)

    @_blas
    def verify_pose(
        self, scene: PreparedScene, template: PreparedTemplate, pose: np.ndarray, *, lenient: bool = False
    ) -> Found | None:
        """The instance a refined pose makes (what :meth:`detect_template` reports for it);
        ``lenient``: with the view test of a cluster that no fit passed (see :meth:`_verify`)."""
        return self._verify(scene, template, np.asarray(pose, dtype=np.float64), lenient=lenient)

    @_blas
    def detect_template(
        self, scene: PreparedScene, template: PreparedTemplate, *, from_colour: bool | None = None
    ) -> list[Found]:
        """Verified instances of one template (before conflicts with other templates).

        The Hough generator's coarse poses come first: those off any one-object cluster are
        refined as they are, those on one also start the cluster generator's batched ICP there
        (``from_colour``: see :meth:`scene_descriptors`)."""
        return self._with_alternatives(scene, template, self._hypotheses(scene, template, from_colour=from_colour))

    def _hypotheses(
        self, scene: PreparedScene, template: PreparedTemplate, *, from_colour: bool | None = None
    ) -> list[Found]:
        """Every generator's verified instances of one template, not yet settled among
        themselves (:meth:`detect_template` up to :meth:`_with_alternatives`)."""
        c = self.config
        coarse = self._hough_coarse(scene, template, from_colour=from_colour) if c.hough_hypotheses else []
        found = self._hough_instances(scene, template, coarse)
        if c.cluster_hypotheses and scene.labels is not None:
            starts: dict[int, list[np.ndarray]] = {}
            for _, _, pose, label in coarse:
                if label >= 0:
                    starts.setdefault(label, []).append(pose)
            found += self._cluster_instances(scene, template, starts)
            if c.packed_hypotheses:
                found += self._packed_instances(scene, template, found)
        return found

    def _threaded_candidates(
        self, scene: PreparedScene, templates: list[PreparedTemplate], workers: int
    ) -> list[Found]:
        """:meth:`candidates` on ``workers`` threads: a job for each template's hypotheses, then
        one for each instance it keeps."""
        plan = self._colour_plan(scene, templates)
        blas = self.config.blas_threads

        def hypotheses(i: int) -> list[Found]:
            # The caller holds the BLAS count; re-entered here so a worker never runs outside it.
            with blas_threads(blas), sharing_cores():
                return self._kept(templates[i], self._hypotheses(scene, templates[i], from_colour=plan[i]))

        def settled(i: int, instance: Found) -> Found:
            with blas_threads(blas), sharing_cores():
                return self._settled(scene, templates[i], instance)

        # A template's hypotheses are one job; each kept instance's turns and fits along the
        # rays are a job of its own, queued as its template's hypotheses come in, so that the
        # last jobs are short ones and no thread idles long at the end. The hypotheses go
        # dearest first (about their working points, see template_cost), a template with turns
        # about a round axis before all: its instances' sweeps come after them (0.1-0.3 s each:
        # the twin's smallest parts, last by their points, ended a view with two of them).
        order = sorted(
            range(len(templates)),
            key=lambda i: (not len(self._turns(templates[i])[1]), -len(templates[i].points), i),
        )  # fmt: skip
        with ThreadPoolExecutor(workers, thread_name_prefix="detect") as pool:
            first = {pool.submit(hypotheses, i): i for i in order}
            jobs: dict[int, list[Future[Found]]] = {}
            for done in as_completed(first):
                i = first[done]
                jobs[i] = [pool.submit(settled, i, instance) for instance in done.result()]
            return [f for i in range(len(templates)) for f in self._gathered(templates[i], [j.result() for j in jobs[i]])]

    def _colour_plan(self, scene: PreparedScene, templates: list[PreparedTemplate]) -> list[bool | None]:
        """Per template, whether its shape-only scene descriptors come from colour SHOT.

        One after another, a template without colours takes them from colour SHOT that an
        earlier one (or an earlier detection) made at the same supports; on threads the order
        in which they run is not known, so this fixes what the one-thread order would do. None:
        decided when asked (its comparable descriptors are colour SHOT, or already made).
        """
        made: set[tuple[float, float]] = set()
        decided: dict[tuple, bool] = {}
        out: list[bool | None] = []
        for template in templates:
            colour = self._colour(scene, template)
            key = (round(template.radius_m, 6), round(template.frame_radius_m, 6))
            comparable = ("comparable", template.radius_m, template.frame_radius_m, colour)
            if colour or comparable in scene.cache:
                out.append(None)
            else:  # the first template that needs these descriptors makes them for the later ones
                out.append(decided.setdefault(comparable, key in made or key in scene.cache))
            if colour:
                made.add(key)
        return out

    def _with_alternatives(self, scene: PreparedScene, template: PreparedTemplate, found: list[Found]) -> list[Found]:
        """One template's instances settled among themselves, each kept one replaced by the best
        of its turns (:meth:`_best_turn`), and, in a single view with a template mesh, fitted
        along the sensor's rays (with no one sensor known, polished on its cluster: :meth:`_polished`)."""
        kept = self._kept(template, found)
        return self._gathered(template, [self._settled(scene, template, instance) for instance in kept])

    def _kept(self, template: PreparedTemplate, found: list[Found]) -> list[Found]:
        """One template's instances settled among themselves: the best ``max_instances``."""
        return self.resolve(found)[: self.config.max_instances]

    @staticmethod
    def _turns(template: PreparedTemplate) -> tuple[np.ndarray, np.ndarray]:
        """The template's near-symmetric turns and its turns about a round axis (none: empty)."""
        none = np.zeros((0, 4, 4))
        return (
            none if template.alternatives is None else template.alternatives,
            none if template.round_turns is None else template.round_turns,
        )

    def _settled(self, scene: PreparedScene, template: PreparedTemplate, instance: Found) -> Found:
        """A kept instance replaced by the best of its turns, fitted along the rays and
        polished (see :meth:`_with_alternatives`); independent of the template's other ones.
        One that shares its cluster with others tries only its sweep's turns about a round axis
        (a flip's points would be its neighbours' too), on what lies in its round hull, and is
        refitted on its crop where no one sensor is known (:meth:`_refit_on_crop`)."""
        alternatives, rounds = self._turns(template)
        if instance.cluster >= 0 and instance.coverage >= self.config.alternative_min_coverage:  # its own cluster
            if not len(alternatives) and not len(rounds):
                return self._polished(scene, template, self._fit_along_rays(scene, template, instance))
            cluster = self._segments(scene)[instance.cluster]  # the first segments are the clusters
            return self._polished(scene, template, self._best_turn(scene, template, instance, alternatives, rounds, cluster))
        if len(rounds):  # beside others: its turns about the round axis, on what lies where those turns do
            hull = self._round_hull(scene, template, instance, rounds)
            settled = self._best_turn(scene, template, instance, alternatives[:0], rounds, hull, swept_only=True)
        else:
            settled = self._fit_along_rays(scene, template, instance)  # not one object's cluster: no better twin
        return self._refit_on_crop(scene, template, settled)

    def _refit_on_crop(self, scene: PreparedScene, template: PreparedTemplate, found: Found) -> Found:
        """``found`` (beside others: no cluster of its own) refined again by the crop's LM-ICP
        (:meth:`_refine`: damped, coarse to fine, its neighbours' points beyond its kernel) where
        no one sensor is known to fit it along the rays (a fused scan, or bare points whose
        sensor was only searched for), and kept where that explains the scene better
        (:meth:`_choice`; ``crop_refit``). Its point-to-plane fits, on a few side faces
        between its neighbours, can leave it turned: a 48 x 44 x 17 mm block lying between
        others in a fused scan stayed 10 degrees off about the vertical, and this fit set it
        within 1 degree (made-up parts' fused scans, seeds 0-15: 66 -> 67 of 72)."""
        if not self.config.crop_refit or scene.sensor_known:
            return found
        refitted = self._verify(scene, template, self._refine(scene, template, found.scene_from_model), lenient=found.lenient)
        return refitted if refitted is not None and self._choice(refitted) > self._choice(found) else found

    def _gathered(self, template: PreparedTemplate, settled: list[Found]) -> list[Found]:
        """A template's settled instances, those turned settled among themselves again."""
        alternatives, rounds = self._turns(template)
        return self.resolve(settled) if len(alternatives) or len(rounds) else settled

    def _polished(self, scene: PreparedScene, template: PreparedTemplate, found: Found) -> Found:
        """``found`` refined once more on its cluster onto the model's faces that are not turned
        down towards the support (``fused_top_faces``), where no one sensor is known (a fused
        scan, or bare points whose sensor was only searched for); kept as it is where that pose
        is not verified on the cluster or holds under ``top_faces_min_score`` of its score.

        No sensor above the support sees those faces, yet the fits pair with them: a wall's
        underside just below its top holds the top's noise that lies inside the part, and
        whatever of the support's noise stays beyond its band pairs with the part's bottom; both
        pull the part up (T-LESS part 07, never tuned on, in a fused scan: 2.6 mm high). Only the
        kept pose is polished so: a turned start with those faces left out fits better than
        before (a flipped part's bottom, now its top, is what its top's points find). The score
        drop allowed is small: a pose pulled up counts more of the part's sides as supported, and
        one that loses more has lost its cluster to another template's guess now and then (a
        T-LESS part 13 in the place of an angle block polished to 14 % less)."""
        c = self.config
        if (
            not c.fused_top_faces or scene.plane is None or found.cluster < 0
            or found.coverage < c.alternative_min_coverage  # not its own cluster: its neighbours' points too
            or scene.sensor_known
        ):  # fmt: skip
            return found
        pose = self._refine_on_segment(
            scene, template, found.scene_from_model, self._segments(scene)[found.cluster], from_above=True
        )
        polished = self._verify(scene, template, pose, lenient=found.lenient)
        held = polished is not None and polished.cluster == found.cluster
        return polished if held and polished.score >= c.top_faces_min_score * found.score else found

    def _best_turn(
        self, scene: PreparedScene, template: PreparedTemplate, instance: Found, alternatives: np.ndarray,
        rounds: np.ndarray, cluster: Segment, *, swept_only: bool = False,
    ) -> Found:
        """The best explanation of an instance's cluster (``cluster``: its own, or what lies in
        its round hull, :meth:`_round_hull`) among its near-symmetric turns (itself refined
        again among them: the turns are refined on its cluster alone, and a pose from another
        fit is not weighed against them as it is), then among the kept one's turns about a
        near-round axis (``rounds``, the template's ``round_turns``; ``swept_only``: only the
        sweep's, for a part beside others: discs touching a box, seeds 0-7, 7 set right against 5
        with the 30-degree turns too, at four fifths of the cost); fitted along the sensor's rays
        where the template has a mesh.

        Near-symmetric parts (a face flipped, a quarter turn) fit a noisy view almost as well.
        The turns about a round axis come second, about the turn kept: weighed with a flip's
        turns too, one of those many would now and then outscore the right one by chance (a
        flipped T-LESS part 30 in the twin's fused scan 3, by 1 %).
        """
        c = self.config
        steps = rounds[:0] if swept_only else rounds  # the turns every alternative_round_step_deg

        # Refined on the instance's cluster alone: the box around a part in a packed scene also
        # holds its neighbours, which pull the turned pose off.
        def turned(start: Found, turns: Iterable[np.ndarray]) -> list[Found]:
            """``start`` turned by each turn, refined and verified: those still on its cluster."""
            held = []
            for turn in turns:
                pose = self._refine_on_segment(scene, template, start.scene_from_model @ turn, cluster)
                other = self._verify(scene, template, pose)
                if other is not None and other.cluster == instance.cluster:
                    held.append(other)
            return held

        mesh = self._ray_mesh(scene, template)
        if mesh is None:
            best = max([instance, *turned(instance, [np.eye(4), *alternatives])], key=self._ranked)
            if not len(rounds):
                return best
            # Turns about the round axis differ by a small feature only, which the working
            # voxels' support and RMSE do not see (T-LESS part 13, complete scans at 0.5 mm of
            # noise: 0.52 mm on the refinement's points for the right turn, 0.66-0.74 for the
            # others, while the choice above ranked one 118 degrees off first). A turn replaces
            # the one kept only where its points lie closer by ``round_turn_evidence`` standard
            # errors: under a fused scan's noise the turns of T-LESS part 30 all lie 1.98-1.99 mm
            # off, and the least of those, 0.1 % below the kept turn's, was 23 degrees off.
            members = self._raw_members(scene, cluster)
            kept = self._surface_residuals(scene, template, best, members)
            for other in turned(best, [*steps, *self._round_sweep(scene, template, best, members, rounds)]):
                residuals = self._surface_residuals(scene, template, other, members)
                gain = kept - residuals
                if (other.lenient <= best.lenient and len(gain) > 1
                        and gain.mean() > c.round_turn_evidence * gain.std() / np.sqrt(len(gain))):  # fmt: skip
                    best, kept = other, residuals
            return best
        # Each turn fitted along the sensor's rays, the one the depth image fits best stays: the
        # rays through the cluster that miss a wrong turn, or meet it off their ranges, and the
        # points seen past it tell it from the part (seeds 0-15 of the bench's twin scenes, every
        # turn fitted: 9 more parts found than by the choice above, support x share explained x
        # tightness; 4 more with the points seen past).
        members = self._raw_members(scene, cluster)
        points = scene.raw.points[members]
        sigma = scene.noise_m * self._noise_factor(scene, template, instance.scene_from_model)

        def weighed(turns: list[Found]) -> list[tuple[Found, np.ndarray, float]]:
            """Each turn with its pose fitted along the rays and what that pose costs."""
            options = []
            for f in turns:
                pose = self._fitted_pose(scene, template, mesh, f)
                cost = ray_cost(mesh, points, scene.viewpoint, sigma, pose, kernel=c.ray_choice_kernel)
                through = self._seen_through(scene, template, mesh, pose, sigma)
                options.append((f, pose, cost * len(points) + through))
            return options

        def ranked(option: tuple[Found, np.ndarray, float]) -> tuple[bool, float]:
            return not option[0].lenient, -option[2]

        best = max(weighed(turned(instance, [np.eye(4), *alternatives]) or [instance]), key=ranked)
        if len(rounds):
            sweep = self._round_sweep(scene, template, best[0], members, rounds)
            best = max([best, *weighed(turned(best[0], [*steps, *sweep]))], key=ranked)
        chosen, pose, _ = best
        if c.ray_fit_final_kernel > 0:  # the kept turn's last stage (the choice's fits stop short of it)
            kept = dataclasses.replace(chosen, scene_from_model=pose)
            pose = self._fitted_pose(scene, template, mesh, kept, [c.ray_fit_final_kernel])
        fitted = self._verify(scene, template, pose, lenient=chosen.lenient)
        return fitted if fitted is not None else chosen

    def _hough_coarse(
        self, scene: PreparedScene, template: PreparedTemplate, *, from_colour: bool | None = None
    ) -> list[tuple[int, float, np.ndarray, int]]:
        """The paper's generator, up to its coarse poses: SHOT correspondences, Hough votes, a
        pose per vote cluster. ``(peak, coarse fitness, pose, the one-object scene cluster it
        lies on or -1)``, best supported first within each peak."""
        c = self.config
        if len(template.descriptors) == 0:
            return []
        scene_desc, template_desc = self._comparable(scene, template, from_colour=from_colour)
        # Correspondences.
        s_idx, t_idx, _ = match_knn(
            scene_desc, template_desc, k=c.match_k, max_squared_distance=c.max_squared_distance, ratio=c.match_ratio
        )
        if len(s_idx) < c.min_votes:
            return []
        at = scene.keypoints[s_idx]
        s_points, s_normals = scene.points[at], scene.normals[at]
        t_points, t_normals = template.keypoints[t_idx], template.keypoint_normals[t_idx]
        # Hough voting for the reference point (the frames' x swept about their normal).
        votes = normal_votes(s_points, s_normals, t_points, t_normals, template.reference, steps=c.rotation_steps)
        owners = np.repeat(np.arange(len(s_idx)), c.rotation_steps)
        peaks = grid_peaks(
            votes, owners, bin_m=c.hough_bin_factor * template.diameter_m, min_votes=c.min_votes,
            max_peaks=c.max_clusters,
        )  # fmt: skip
        inlier = c.pose_inlier_factor * template.diameter_m
        rng = np.random.default_rng(0)
        # Coarse poses of every peak first: (peak, support, pose, the one-object cluster it lies on).
        coarse: list[tuple[int, float, np.ndarray, int]] = []
        for peak, members in enumerate(peaks):
            corr = unique_ints(owners[members])
            if len(members) > c.max_hypotheses:
                members = rng.choice(members, c.max_hypotheses, replace=False)
            if len(corr) > c.max_checks:
                corr = rng.choice(corr, c.max_checks, replace=False)
            # Pose per peak: the distinct poses most of its correspondences agree with.
            poses = normal_poses(s_points, s_normals, t_points, t_normals, members, steps=c.rotation_steps)
            candidates = consensus_poses(
                poses, s_points[corr], t_points[corr], inlier_m=inlier, count=c.poses_per_cluster
            )
            # Ranked by how much of the model the scene supports (cheap, on a few hundred points).
            ranked = sorted(
                (self._coarse_fitness(scene, template, pose, label=True) + (pose,) for pose, _ in candidates),
                key=lambda x: -x[0],
            )
            coarse += [(peak, fitness, pose, label) for fitness, label, pose in ranked[: c.refine_per_cluster]]
        return coarse

    def _hough_instances(
        self, scene: PreparedScene, template: PreparedTemplate, coarse: list[tuple[int, float, np.ndarray, int]]
    ) -> list[Found]:
        """The paper's generator, its coarse poses (:meth:`_hough_coarse`) refined and verified:
        per peak, the best instance."""
        c = self.config
        # On a cluster that holds one object only the best-supported coarse poses are refined,
        # by default none: they start the cluster generator's batched ICP there, among its own
        # starts, and are refined on that cluster alone. What this generator refines itself is
        # what no one-object cluster holds: parts that touch.
        allowed: set[int] = set()
        by_label: dict[int, int] = {}
        for i in sorted(range(len(coarse)), key=lambda i: -coarse[i][1]):
            label = coarse[i][3]
            if label < 0 or by_label.get(label, 0) < c.hough_refine_per_object:
                allowed.add(i)
                if label >= 0:
                    by_label[label] = by_label.get(label, 0) + 1
        found: list[Found] = []
        best_coarse = 0.0
        best: Found | None = None
        for i, (peak, fitness, pose, _) in enumerate(coarse):
            if i and coarse[i - 1][0] != peak:
                if best is not None:
                    found.append(best)
                best = None
            # Refining is the dear part: only poses about as well supported as the best yet.
            if fitness < max(c.min_coarse_fitness, c.coarse_ratio * best_coarse):
                continue
            best_coarse = max(best_coarse, fitness)
            if i not in allowed:
                continue
            refined = self._refine(scene, template, pose)
            instance = self._verify(scene, template, refined)
            if instance is not None and (best is None or self._choice(instance) > self._choice(best)):
                best = instance
        if best is not None:
            found.append(best)
        return found

    def _segments(self, scene: PreparedScene) -> list[Segment]:
        """What the cluster generator tries one object on (see :func:`.clusters.segments`):
        the clusters first, by label, then unions of close ones and pieces of one (made once
        per scene)."""
        c = self.config

        def make() -> list[Segment]:
            return segments(
                scene.points, scene.labels, merge_gap_m=c.cluster_merge_gap_m,
                split_radius_m=c.cluster_split_radius_m, min_points=c.cluster_min_points,
            )  # fmt: skip

        return _once(scene.cache, "segments", make)

    def _cluster_instances(
        self, scene: PreparedScene, template: PreparedTemplate, starts: dict[int, list[np.ndarray]] | None = None
    ) -> list[Found]:
        """The second generator: per segment (a cluster, or clusters joined or split), poses
        from principal axes and resting faces (and ``starts``: more poses by cluster label),
        ranked by a batched ICP of the segment onto the template, the best refined and
        verified."""
        c = self.config
        rng = np.random.default_rng(0)
        found: list[Found] = []
        every = self._segments(scene)
        covered: dict[int, float] = {}  # cluster -> the share of it this template's best instance explains
        largest = self._one_object_extent(template)
        for segment in every:
            members = segment.members
            if segment.extent > largest or len(members) < c.min_inliers // 2:
                continue
            if (
                -1 in segment.labels and every[max(segment.labels)].extent <= largest
                and covered.get(max(segment.labels), 0.0) >= c.alternative_min_coverage
            ):
                continue  # a piece of a cluster that this template explains whole
            if len(segment.labels) > 1 and -1 not in segment.labels and any(
                covered.get(label, 0.0) >= c.alternative_min_coverage for label in segment.labels
            ):
                # A union with a cluster that this template already explains (as far as
                # alternative_min_coverage asks of an instance): that cluster was no cut part.
                continue
            pick = members if len(members) <= c.cluster_points else rng.choice(members, c.cluster_points, replace=False)
            cluster = scene.points[pick]
            facing, facing_normals = self._facing_points(template)
            poses = initial_poses(
                cluster, template.points, template.rests if template.rests is not None else np.zeros((0, 3, 3)),
                plane=scene.plane, yaws=c.cluster_yaws, hull=self._hull(template),
                normals=facing_normals if c.cluster_facing_cell_m > 0 else None, viewpoint=scene.viewpoint,
                facing_cell_m=c.cluster_facing_cell_m, facing=facing,
            )  # fmt: skip
            swept = len(poses)
            more = [pose for label in sorted(segment.labels) for pose in (starts or {}).get(label, [])]
            if more:
                poses = np.concatenate([poses, np.stack(more)])
            view = None
            if c.cluster_view_ranking and scene.viewpoint is not None:
                view = functools.partial(self._view_support, scene, template)
            origins: list[np.ndarray] = []
            poses, share = batched_icp(
                poses, cluster, template.tree, template.points,
                thresholds=c.cluster_icp_thresholds_m, keep=c.cluster_icp_keep,
                view=view, view_from=c.cluster_view_iteration, view_gap=c.cluster_share_gap,
                coarse=self._grid(template), coarse_from_m=c.cluster_grid_from_m, share_kept=c.cluster_share_kept,
                origins=origins,
            )  # fmt: skip
            # The cluster lies on the model: a template that cannot explain most of it is not it
            # (a union of clusters or a piece of one: nearly all, it must be one object whole),
            # and only poses about as good as the best are worth refining.
            good = share >= (c.cluster_min_share if len(segment.labels) == 1 else c.segment_min_share)
            if good.any():
                near_best = share >= share.max() - c.cluster_share_gap
                # The sweep's best stays as well: a Hough start settled wrongly can explain more
                # of the cluster than a sweep pose still converging (a large part, 15 degrees off).
                from_sweep = np.flatnonzero(good & (origins[0] < swept))
                if len(from_sweep):
                    near_best[from_sweep[0]] = True
                good &= near_best
            poses = poses[good]
            tries = _distinct(poses, c.cluster_refine, template.diameter_m * 0.05)
            refined = [self._refine_on_segment(scene, template, pose, segment) for pose in tries]
            best = self._best_on(segment, [self._verify(scene, template, pose) for pose in refined])
            if best is None and tries and scene.viewpoint is not None and share.max() >= c.thin_retry_share:
                # The template explains the segment, yet no fit of it held: the best is fitted
                # again without thin walls' back faces, onto which a seen front can settle,
                refined.append(self._refine_on_segment(scene, template, tries[0], segment, thin_backs=False))
                best = self._best_on(segment, [self._verify(scene, template, refined[-1])])
                if best is None:
                    # and failing that the fits are judged as a thin or far part's view needs.
                    best = self._best_on(segment, [self._verify(scene, template, pose, lenient=True) for pose in refined])
            if best is not None:
                found.append(best)
                covered[best.cluster] = max(covered.get(best.cluster, 0.0), best.coverage)
        return found

    def _best_on(self, segment: Segment, instances: list[Found | None]) -> Found | None:
        """The verified instance on the segment's clusters that explains its cluster best."""
        held = [f for f in instances if f is not None and f.cluster in segment.labels]
        return max(held, key=self._choice, default=None)

    def _packed_instances(self, scene: PreparedScene, template: PreparedTemplate, known: list[Found]) -> list[Found]:
        """The third generator, for parts that touch: on each cluster too large for the template,
        the template resting on the support (each face, ``cluster_yaws`` turns) over seeds
        ``packed_seed_spacing_m`` apart, ranked by :func:`occupancy_support`; the best
        ``packed_climb`` climb that grid (:func:`climb_on_occupancy`). The best ``packed_refine``
        that differ (and lie away from the ``known`` instances, which the other generators
        found, or are turned from them and their near-symmetric and round turns by
        ``packed_distinct_deg`` or more: a known pose turned wrongly would leave no start near
        the right one) are fitted onto the scene, verified, and fitted at last on the scene
        points they explain; each also turned about the support's normal by the multiples of
        1/``packed_turns`` of a turn (the grid ranks a part turned half round about as high: it
        fills much the same cells), the best of those staying. The ``known`` instances on the
        cluster are fitted so too, as they are."""
        c = self.config
        if scene.plane is None or template.rests is None or not len(template.rests) or c.packed_refine == 0:
            return []
        # Over this, a cluster may hold several parts (its extent measured as the template's
        # diameter is: an L-shaped part's own cluster reaches 1.2 x it, and is tried as one too).
        several = c.cluster_extent_factor * template.diameter_m
        apart = 0.25 * template.diameter_m
        taken = np.array([f.scene_from_model for f in known]).reshape(-1, 4, 4)
        # A known pose and its turns that the template nearly repeats under (its near-symmetries
        # and its turns about a round axis): a start turned like one of those is no new start.
        alternatives, rounds = self._turns(template)
        repeats = np.concatenate([np.eye(4)[None], alternatives, rounds])[:, :3, :3]
        taken_turns = np.einsum("kij,sjl->ksil", taken[:, :3, :3], repeats)
        alike_trace = 1 + 2 * np.cos(np.radians(c.packed_distinct_deg))  # trace(R1^T R2) over it: turned less

        def away(poses: np.ndarray) -> np.ndarray:  # from what the other generators found, or turned from it
            # (a 95 mm tee beside others: Hough's pose of it, 122 degrees off and 30 mm away, blocked every start on it)
            if not len(taken):
                return poses
            near = np.linalg.norm(poses[:, None, :3, 3] - taken[None, :, :3, 3], axis=2) <= apart
            alike = (np.einsum("pij,ksij->pks", poses[:, :3, :3], taken_turns) > alike_trace).any(axis=2)
            return poses[~(near & alike).any(axis=1)]

        points, normals = self._facing_points(template)
        centre = template.points.mean(axis=0)
        up = scene.plane[:3]
        found: list[Found] = []
        for segment in self._segments(scene):
            if len(segment.labels) > 1 or -1 in segment.labels or segment.extent <= several:
                continue  # only whole clusters, and those that may hold several objects
            cluster = scene.points[segment.members]
            seeds = cluster[grid_subsample(cluster - np.outer(cluster @ up, up), c.packed_seed_spacing_m)]
            rotations, translations = resting_poses(
                seeds, centre, self._hull(template), template.rests,
                plane=scene.plane, yaws=c.cluster_yaws,
            )  # fmt: skip
            towards = None
            if scene.viewpoint is not None:
                towards = scene.viewpoint - cluster.mean(axis=0)
                towards /= np.linalg.norm(towards)
            # The cluster's grid is the same for every template: made once per scene.
            make = functools.partial(occupancy, cluster, c.packed_cell_m, c.packed_reach_m)
            grid = _once(scene.cache, ("occupancy", segment.key), make)
            support = occupancy_support(
                rotations, translations, points, normals, grid,
                cell_m=c.packed_cell_m, towards=towards, sample=c.packed_sample,
            )  # fmt: skip
            seed_of, rotation_of = np.unravel_index(np.argsort(-support, axis=None, kind="stable"), support.shape)
            poses = np.tile(np.eye(4), (len(seed_of), 1, 1))
            poses[:, :3, :3], poses[:, :3, 3] = rotations[rotation_of], translations[seed_of, rotation_of]
            poses = away(poses)
            if c.packed_climb and len(poses):
                top = poses[: c.packed_climb]
                top[:, :3, :3], top[:, :3, 3], gained = climb_on_occupancy(
                    top[:, :3, :3], top[:, :3, 3], points, normals, grid, up=up, centre=centre,
                    cell_m=c.packed_cell_m, turn_rad=np.pi / c.cluster_yaws, shift_m=c.packed_seed_spacing_m / 2,
                    rounds=c.packed_climb_rounds, towards=towards, sample=c.packed_climb_sample,
                )  # fmt: skip
                poses = away(top[np.argsort(-gained, kind="stable")])
            # The other generators' instances on this cluster start here too: their ICP (on
            # the crop, or a cluster sample) may have been pulled off by the neighbours' points.
            inside = np.zeros(len(scene.points), dtype=bool)
            inside[segment.members] = True
            ours = [f.scene_from_model for f in known if len(f.support) and inside[f.support].mean() > 0.5]
            starts = [[pose] for pose in ours] + [
                _turned_about(start, up, centre, c.packed_turns)
                for start in _distinct(poses, c.packed_refine, apart, turn_deg=c.packed_distinct_deg)
            ]
            for tries in starts:
                best: Found | None = None
                for turned in tries:
                    instance = self._verify(scene, template, self._refine_onto_scene(scene, template, turned))
                    if instance is None or instance.seen < c.packed_min_seen:
                        continue
                    own = Segment(instance.support, 0.0, frozenset({-1}), segment.key)
                    pose = self._refine_on_segment(scene, template, instance.scene_from_model, own)
                    polished = self._verify(scene, template, pose)
                    if polished is not None and polished.seen >= c.packed_min_seen and self._choice(polished) > self._choice(instance):
                        instance = polished
                    if best is None or self._choice(instance) > self._choice(best):
                        best = instance
                if best is not None:
                    found.append(best)
        return found

    def _merit(self, found: Found) -> float:
        """How well an instance explains what the scene shows of it: its support x, in a single
        view, the share of its visible surface that was seen (support alone favours the larger
        template, and the twin that predicts more surface than was seen) x how tight its fit
        is, to ``choice_rmse_power`` (a twin turned half a turn, or another template laid on the
        same part, often has as much support, a tenth of a millimetre or two worse)."""
        c = self.config
        seen = found.seen if found.viewed else 1.0
        return found.score * seen * (c.max_rmse_m / max(found.rmse_m, 1e-6)) ** c.choice_rmse_power

    def _choice(self, found: Found) -> float:
        """How well an instance explains its cluster: its merit (above) x how closely it
        explains the cluster's points (soft, so a pose a few mm better wins over its
        near-symmetric twin) x the share of them it explains at all, to
        ``choice_coverage_power`` (a cluster is one object: a smaller template that leaves an
        end of it unexplained is not it, however well the scene supports its own visible
        surface)."""
        if found.cluster < 0:
            return self._merit(found)
        return self._merit(found) * found.explained * found.coverage**self.config.choice_coverage_power

    def _ranked(self, found: Found) -> tuple[bool, float]:
        """A cluster's explanations in order: any that passed the strict view test before one
        that passed only the lenient test (see :meth:`_verify`), then by :meth:`_choice`."""
        return not found.lenient, self._choice(found)

    def resolve(self, candidates: list[Found]) -> list[Found]:
        """Best first (by :meth:`_merit`); drop an instance whose scene support lies mostly (over
        ``max_overlap``) on a better one's posed surface (both counted in ``overlap_cell_m``
        voxels).

        A cluster of the scene that holds one object (see ``Found.cluster``) keeps only its
        best explanation (share of the template supported x share of the cluster explained),
        whichever generator or template made it (one of the lenient view test only where none
        passed the strict one).
        """
        if self.config.cluster_hypotheses:
            best: dict[int, Found] = {}
            rest: list[Found] = []
            for candidate in candidates:
                if candidate.cluster < 0:
                    rest.append(candidate)
                elif candidate.cluster not in best or self._ranked(candidate) > self._ranked(best[candidate.cluster]):
                    best[candidate.cluster] = candidate
            candidates = rest + list(best.values())
        kept: list[Found] = []
        claimed = np.zeros(0, dtype=np.int64)
        for candidate in sorted(candidates, key=lambda f: (-self._merit(f), f.name)):
            if len(candidate.support_cells) and len(claimed):
                shared = np.isin(candidate.support_cells, claimed).mean()
                if shared > self.config.max_overlap:
                    continue
            kept.append(candidate)
            claimed = unique_ints(np.r_[claimed, candidate.surface_cells])
        return kept

    # Private interface ----------------------------------------------------------------------
    def _radii(self, diameter_m: float) -> tuple[float, float]:
        """Descriptor and frame supports of a template this large (rounded: shared scene work)."""
        c = self.config
        step = c.radius_step_m

        def rounded(factor: float) -> float:
            return max(c.min_radius_m, round(factor * diameter_m / step) * step)

        return rounded(c.descriptor_radius_factor), rounded(c.frame_radius_factor)

    def _shot(
        self,
        points: np.ndarray,
        normals: np.ndarray,
        lab: np.ndarray | None,
        tree: cKDTree,
        keypoints: np.ndarray,
        radius_m: float,
        frame_radius_m: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Descriptors at ``keypoints`` (indices into ``points``). A support over 3 cm is sampled
        on a grid ``support_spacing_factor`` x its radius (as densely, in supports, as a 3 cm
        one at the working voxel): its cost grows as its area otherwise, and a 25 cm part's
        took seconds, for no steadier a histogram. On ``workers`` threads: a scene's are made by
        the first template job that needs them while the others wait for them."""
        c = self.config
        centres, centre_normals = points[keypoints], normals[keypoints]
        centre_lab = None if lab is None else lab[keypoints]
        spacing = _coarser(c.support_spacing_factor, max(radius_m, frame_radius_m), c.voxel_m)
        if spacing:
            kept = grid_subsample(points, spacing)
            points, normals, lab = points[kept], normals[kept], None if lab is None else lab[kept]
            tree = cKDTree(points)
        return shot_descriptors(
            points, normals, centres, radius_m=radius_m, lab=lab, keypoint_lab=centre_lab, tree=tree,
            max_neighbours=c.descriptor_max_neighbours, frame_radius_m=frame_radius_m,
            keypoint_normals=centre_normals, min_normal_cos=c.facing_cos, workers=c.workers, threads=c.workers,
        )  # fmt: skip

    def scene_descriptors(
        self,
        scene: PreparedScene,
        radius_m: float,
        frame_radius_m: float,
        *,
        colour: bool | None = None,
        from_colour: bool | None = None,
    ) -> np.ndarray:
        """The scene keypoints' raw descriptors at these supports (computed once per scene).

        ``colour`` None: colour SHOT where the scene has colours (and colour is on); False: SHOT
        alone, taken from colour SHOT already made at these supports, else made without the
        colour histograms (what a template without colours is compared with: the colour half
        is most of the work). ``from_colour`` (with ``colour`` False) fixes which of the two
        (None: colour SHOT if already made): detection on threads decides it for each template
        as one thread would (see ``Detector._colour_plan``).
        """
        can = scene.colours is not None and self.config.colour
        colour = can if colour is None else (colour and can)
        key = (round(radius_m, 6), round(frame_radius_m, 6))
        if colour or (key in scene.cache if from_colour is None else (from_colour and can)):
            out = _once(scene.cache, key, lambda: self._scene_shot(scene, True, radius_m, frame_radius_m))
            return out if colour or out.shape[1] == SHOT_LENGTH else shape_part(out)
        return _once(scene.cache, ("shape", *key), lambda: self._scene_shot(scene, False, radius_m, frame_radius_m))

    def _scene_shot(self, scene: PreparedScene, colour: bool, radius_m: float, frame_radius_m: float) -> np.ndarray:
        """Raw descriptors of the scene's keypoints at these supports: every Harris-3D one, the
        grid's thinned to ``scene_spacing_factor`` x the support where that is coarser than
        ``scene_spacing_m`` (a large template's support spans many grid points, and each costs
        as its support's area). The rest are zero: they match nothing."""
        c = self.config
        spacing = _coarser(c.scene_spacing_factor, radius_m, c.scene_spacing_m)
        chosen = np.arange(len(scene.keypoints))
        if spacing:
            grid = scene.keypoints[scene.harris :]
            chosen = np.r_[np.arange(scene.harris), scene.harris + grid_subsample(scene.points[grid], spacing)]
        lab = rgb_to_lab(scene.colours) if colour else None
        made = self._shot(
            scene.points, scene.normals, lab, scene.tree, scene.keypoints[chosen], radius_m, frame_radius_m
        )[0]  # fmt: skip
        if len(chosen) == len(scene.keypoints):
            return made
        out = np.zeros((len(scene.keypoints), made.shape[1]), dtype=made.dtype)
        out[chosen] = made
        return out

    def _colour(self, scene: PreparedScene, template: PreparedTemplate) -> bool:
        """Whether template and scene are compared as colour SHOT (both have colour)."""
        return (
            template.descriptors.shape[1] == SHOT_COLOUR_LENGTH
            and scene_width(scene, self.config) == SHOT_COLOUR_LENGTH
        )

    def _comparable(
        self, scene: PreparedScene, template: PreparedTemplate, *, from_colour: bool | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Both as colour SHOT when both have colour, else both as SHOT (then x-invariant);
        the scene's kept per supports and width, the template's per template."""
        colour = self._colour(scene, template)
        invariant = self.config.azimuth_invariant

        def scene_side() -> np.ndarray:
            s = self.scene_descriptors(
                scene, template.radius_m, template.frame_radius_m, colour=colour, from_colour=from_colour
            )
            return azimuth_invariant(s) if invariant else s

        def template_side() -> np.ndarray:
            t = template.descriptors
            if t.shape[1] > SHOT_LENGTH and not colour:
                t = shape_part(t)
            return azimuth_invariant(t) if invariant else t

        s = _once(scene.cache, ("comparable", template.radius_m, template.frame_radius_m, colour), scene_side)
        return s, _once(template.cache, ("comparable", colour, invariant), template_side)

    def _coarse_fitness(
        self, scene: PreparedScene, template: PreparedTemplate, pose: np.ndarray, *, label: bool = False
    ) -> float | tuple[float, int]:
        """Share of a few hundred model points with a scene point within two inlier distances;
        with ``label``, also the scene cluster most of those scene points belong to when it
        holds one object of this template's size (else -1)."""
        moved = transform_points(pose, template.points[template.sparse])
        distance, index = scene.tree.query(moved, distance_upper_bound=2 * self.config.inlier_m, workers=1)
        hit = np.isfinite(distance)
        fitness = float(hit.mean())
        if not label:
            return fitness
        owner = -1
        if scene.labels is not None and hit.any():
            owners = scene.labels[index[hit]]
            owners = owners[owners >= 0]
            if len(owners):
                owner = int(np.bincount(owners).argmax())
                if self._segments(scene)[owner].extent > self._one_object_extent(template):
                    owner = -1  # several objects: every peak on it may be one
        return fitness, owner

    def _view_support(
        self, scene: PreparedScene, template: PreparedTemplate, poses: np.ndarray
    ) -> np.ndarray:
        """Per pose ``(H,)``: the share of a few hundred model points that the sensor could see
        at that pose and the scene supports (within the inlier distance, normals agreeing: a
        looser one lets a flipped pose's larger visible surface win),
        less the share it saw past (model surface in free space); zeros without a viewpoint.

        Scored on the model, not the cluster: a turned or flipped pose that still puts the
        cluster on the model leaves visible model surface unexplained or seen through.
        """
        c = self.config
        if not len(poses):
            return np.zeros(0)
        sparse = template.sparse[:: max(1, len(template.sparse) // c.cluster_view_points)]
        rotations = poses[:, :3, :3]
        moved = apply_poses(poses, template.points[sparse]).reshape(-1, 3)
        normals = np.einsum("hij,nj->hni", rotations, template.normals[sparse]).reshape(-1, 3)
        evidence = view_evidence(scene, moved, normals, 2 * c.inlier_m, c.voxel_m)
        if evidence is None:
            return np.zeros(len(poses))
        visible, through = evidence
        at = np.flatnonzero(visible)  # only what the sensor could see counts: query just that
        distance, index = scene.tree.query(moved[at], distance_upper_bound=c.inlier_m, workers=1)
        found = np.isfinite(distance)
        cos = np.einsum("ij,ij->i", normals[at[found]], scene.normals[index[found]])
        found[found] = (cos if scene.oriented else np.abs(cos)) >= c.normal_agreement
        supported = np.zeros(len(moved), dtype=bool)
        supported[at[found]] = True
        shape = (len(poses), len(sparse))
        return supported.reshape(shape).mean(axis=1) - through.reshape(shape).mean(axis=1)

    def _noise_factor(self, scene: PreparedScene, template: PreparedTemplate, pose: np.ndarray) -> float:
        """How much noisier the scene is where the posed template is than at the reference
        range (1 when nearer, or when the noise was not measured), up to ``max_noise_factor``."""
        if scene.viewpoint is None or scene.noise_exponent <= 0 or scene.reference_range_m <= 0:
            return 1.0
        at = float(np.linalg.norm(pose[:3, :3] @ template.reference + pose[:3, 3] - scene.viewpoint))
        factor = (at / scene.reference_range_m) ** scene.noise_exponent
        return float(np.clip(factor, 1.0, self.config.max_noise_factor))

    def _support(
        self, scene: PreparedScene, template: PreparedTemplate, pose: np.ndarray, distance_m: float
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """(share of model points supported, distances (inf: unsupported), scene index).

        A model point is supported by its nearest scene point within ``distance_m`` whose
        normal agrees with the model's there: a surface seen from the other side (a model
        upside down in the table) supports nothing. Where the scene's normal signs were only
        guessed (no normals, no viewpoint) the lines are compared instead.
        """
        moved = transform_points(pose, template.points)
        distance, index = scene.tree.query(
            moved, distance_upper_bound=distance_m, workers=query_workers(len(moved), own_threads(self.config.workers))
        )
        found = np.isfinite(distance)
        cos = np.einsum("ij,ij->i", template.normals[found] @ pose[:3, :3].T, scene.normals[index[found]])
        if not scene.oriented:  # guessed signs: only the normals' lines can be compared
            cos = np.abs(cos)
        found[found] = cos >= self.config.normal_agreement
        distance = np.where(found, distance, np.inf)
        return float(found.mean()), distance, index

    def _sinks(self, scene: PreparedScene, template: PreparedTemplate, pose: np.ndarray) -> bool:
        """Whether the posed template reaches below the support plane by more than
        ``max_sink_m``. Everything below that plane was cut from the scene, so no scene point
        inside the model could show the fault there: a larger part posed on a smaller one's
        points sinks into the table (8.5 mm in the twin's cluttered view 0).

        Only a plane that spreads well beyond the part is its support (``support_extent``):
        in a scene of parts alone the largest plane is a face of one of them."""
        c = self.config
        if scene.plane is None or scene.plane_area_m2 < (c.support_extent * template.diameter_m) ** 2:
            return False
        lowest = float((transform_points(pose, self._hull(template)) @ scene.plane[:3]).min() + scene.plane[3])
        return lowest < -c.max_sink_m

    def _crop(self, scene: PreparedScene, template: PreparedTemplate, pose: np.ndarray, cloud: Cloud) -> np.ndarray:
        """Indices of ``cloud`` inside the posed template's box enlarged by the margin."""
        local = transform_points(np.linalg.inv(pose), cloud.points)
        margin = self.config.crop_margin_m
        inside = np.all((local >= template.bbox_min - margin) & (local <= template.bbox_max + margin), axis=1)
        return np.flatnonzero(inside)

    def _one_object_extent(self, template: PreparedTemplate) -> float:
        """The largest segment extent (``Segment.extent``) that may hold one object of the
        template: ``cluster_extent_factor`` x the larger of its box diagonals in its own and in
        its principal axes (found once). A segment's extent is the lesser of its boxes in the
        scene's and in its principal axes, and an L-shaped part's principal axes are turned from
        its edges: a step's box in them is 1.2 x its diameter, and a tumbled one's cluster was
        taken for several objects."""
        span = _once(template.cache, "span", lambda: max(template.diameter_m, principal_extent(template.points)))
        return self.config.cluster_extent_factor * span

    @staticmethod
    def _hull(template: PreparedTemplate) -> np.ndarray:
        """The template's convex hull vertices (found once)."""
        return _once(template.cache, "hull", lambda: hull_points(template.points))

    def _facing_points(self, template: PreparedTemplate) -> tuple[np.ndarray, np.ndarray]:
        """The template's points and normals on a grid of 0.6 facing cells (found once):
        enough to fill the start poses' depth buffers, a fraction of the points to sort."""

        def make() -> tuple[np.ndarray, np.ndarray]:
            pick = grid_subsample(template.points, 0.6 * self.config.cluster_facing_cell_m)
            return template.points[pick], template.normals[pick]

        return _once(template.cache, "facing", make)

    def _grid(self, template: PreparedTemplate) -> NearestGrid | None:
        """The template's nearest-point grid for the batched ICP (built once; None: off)."""
        c = self.config
        if c.cluster_grid_cell_m <= 0:
            return None
        margin = max(c.cluster_icp_thresholds_m)
        return _once(template.cache, "grid", lambda: NearestGrid(template.points, c.cluster_grid_cell_m, margin))

    @staticmethod
    def _fine_tree(template: PreparedTemplate) -> cKDTree:
        """A k-d tree of the template at the refinement voxel (built once)."""
        return _once(
            template.cache, "fine_tree",
            lambda: cKDTree(template.fine.points) if template.fine is not None else template.tree,
        )  # fmt: skip

    @staticmethod
    def _fine(template: PreparedTemplate) -> Cloud:
        """The template at the refinement voxel, with normals (its working points where it has
        none): what the refinements pair with, as fine as the scene points they fit."""
        return template.fine if template.fine is not None else Cloud(template.points, None, template.normals)

    def _refine(self, scene: PreparedScene, template: PreparedTemplate, pose: np.ndarray) -> np.ndarray:
        """LM-ICP (fusion's, geometric) of the scene points inside the instance's enlarged box
        onto the template (scene -> model: every scene point of the instance lies on the model,
        while the model's unseen sides have nothing to pair with); the template's target
        pyramid is built once and kept."""
        crop = scene.raw.points[self._crop(scene, template, pose, scene.raw)]
        if len(crop) < 20:
            return pose

        def make() -> list:
            fine = self._fine(template)
            # Every level built now (register builds them all anyway): its levels are filled
            # lazily, which two threads must not do at once.
            return list(self._icp.pyramid(fine))

        pyramid = _once(template.cache, "pyramid", make)
        result = self._icp.register(Cloud(crop), pyramid, initial=np.linalg.inv(pose))
        return np.linalg.inv(result.target_from_source)

    def _refine_onto_scene(self, scene: PreparedScene, template: PreparedTemplate, pose: np.ndarray) -> np.ndarray:
        """Point-to-plane ICP (Open3D's) of the template's points onto the scene's working points
        near it, pairing ever closer (``packed_refine_thresholds_m``): model -> scene, since
        the scene around a part that touches others holds theirs too, and a close start only
        needs the model's own surface to find its own. In a single view, thin walls' back
        faces are left out (:meth:`_pairable`)."""
        import open3d as o3d

        c = self.config
        near = scene.tree.query_ball_point(pose[:3, 3], 0.5 * template.diameter_m + c.crop_margin_m)
        if len(near) < 20:
            return pose
        points = self._facing_points(template)[0]
        target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene.points[near]))
        target.normals = o3d.utility.Vector3dVector(scene.normals[near])
        estimation = o3d.pipelines.registration.TransformationEstimationPointToPlane()
        criteria = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=c.cluster_refine_iterations)
        start = pose
        with open3d_threads(c.open3d_threads):
            for threshold in c.packed_refine_thresholds_m:
                pairable = self._pairable(scene, template, pose, facing=True)
                source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[pairable]))
                pose = o3d.pipelines.registration.registration_icp(
                    source, target, threshold, pose, estimation, criteria
                ).transformation
        pose = np.asarray(pose)
        # The scene's normals on a part under 2 cm thick (12 mm neighbourhoods) are no planes
        # to slide on: a fit that carries the part's centre farther than a refinement would
        # has left it (an arrow's shaft flew off by several diameters); the start is kept.
        if _centre_shift(start, pose, template) > c.cluster_refine_max_shift * template.diameter_m:
            return start
        return pose

    def _pairable(self, scene: PreparedScene, template: PreparedTemplate, pose: np.ndarray, *, facing: bool) -> np.ndarray:
        """Which model points (posed by ``pose``; ``facing``: of :meth:`_facing_points`, else
        all) a single view's points may pair with in ICP: all but the back faces of thin walls
        (:meth:`_thin`) that face away from the sensor. Such a face lies a wall's thickness
        behind the seen front one, and pairing with it pulls the fit that far off; a thicker
        part's back lies beyond the pairing distances."""
        points, normals = self._pairing_points(template, facing=facing)
        if scene.viewpoint is None:
            return np.ones(len(points), dtype=bool)
        towards = scene.viewpoint - transform_points(pose, points)
        towards /= np.linalg.norm(towards, axis=1, keepdims=True)
        away = np.einsum("ij,ij->i", normals @ pose[:3, :3].T, towards) < -self.config.sensor_side_slack
        keep = ~(away & self._thin(template, facing=facing))
        return keep if keep.sum() >= 20 else np.ones(len(points), dtype=bool)

    def _pairing_points(self, template: PreparedTemplate, *, facing: bool) -> tuple[np.ndarray, np.ndarray]:
        """The model points and normals an ICP pairs with: of :meth:`_facing_points`, or all."""
        return self._facing_points(template) if facing else (template.points, template.normals)

    def _thin(self, template: PreparedTemplate, *, facing: bool) -> np.ndarray:
        """Which model points (as in :meth:`_pairable`) lie on a wall thinner than
        ``thin_wall_m``: a face turned the other way lies that near behind them (found once)."""
        c = self.config

        def make() -> np.ndarray:
            points, normals = self._pairing_points(template, facing=facing)
            thin = np.zeros(len(points), dtype=bool)
            for depth in np.arange(c.voxel_m / 2, c.thin_wall_m + 1e-9, c.voxel_m / 2):
                distance, index = template.tree.query(points - depth * normals, distance_upper_bound=c.voxel_m)
                near = np.flatnonzero(np.isfinite(distance))
                opposite = np.einsum("ij,ij->i", template.normals[index[near]], normals[near]) < -0.5
                thin[near[opposite]] = True
            return thin

        return _once(template.cache, ("thin", facing), make)

    def _raw_members(self, scene: PreparedScene, segment: Segment) -> np.ndarray:
        """Indices of the scene's refinement-resolution points whose working point is the segment's."""

        def raw_nearest() -> np.ndarray:
            _, nearest = scene.tree.query(
                scene.raw.points, distance_upper_bound=self.config.voxel_m,
                workers=query_workers(len(scene.raw.points), own_threads(self.config.workers)),
            )
            return nearest  # len(scene.points): far from every working point

        inside = np.zeros(len(scene.points) + 1, dtype=bool)
        inside[segment.members] = True
        return np.flatnonzero(inside[_once(scene.cache, "raw_nearest", raw_nearest)])

    def _ray_mesh(self, scene: PreparedScene, template: PreparedTemplate) -> MeshRays | None:
        """The template's mesh for casting rays, where its poses are fitted along the sensor's
        rays: a single view whose sensor is known (not searched, see PreparedScene) and noise
        measured, a template with a mesh. Built once per template."""
        if not self.config.ray_fit or template.mesh_vertices is None or template.mesh_triangles is None:
            return None
        if not scene.sensor_known or scene.noise_m <= 0:
            return None
        return _once(
            template.cache, "mesh_rays",
            lambda: MeshRays(template.mesh_vertices, template.mesh_triangles, threads=self.config.workers),
        )  # fmt: skip

    def _seen_through(
        self, scene: PreparedScene, template: PreparedTemplate, mesh: MeshRays, pose: np.ndarray, sigma_m: float
    ) -> int:
        """How many scene points (the support's too) the sensor saw past where the posed mesh
        would have stopped its rays, by more than ``ray_choice_kernel`` sigmas: each costs what a
        ray that misses costs, as a wrong turn that stands out where the part does not would
        have hidden the table behind it."""
        tree, ranges = scene.rays
        centre = pose[:3, :3] @ template.reference + pose[:3, 3]
        towards = centre - scene.viewpoint
        distance = float(np.linalg.norm(towards))
        if distance <= template.diameter_m:
            return 0
        near = tree.query_ball_point(towards / distance, r=template.diameter_m / distance)
        if not near:
            return 0
        directions = tree.data[near]
        met, _ = mesh.cast(pose[:3, :3].T @ (scene.viewpoint - pose[:3, 3]), directions @ pose[:3, :3])
        return int(np.count_nonzero(met < ranges[near] - self.config.ray_choice_kernel * sigma_m))

    def _round_sweep(
        self, scene: PreparedScene, template: PreparedTemplate, found: Found, members: np.ndarray, rounds: np.ndarray
    ) -> list[np.ndarray]:
        """The turns about the template's round axis (that of ``rounds``), every
        ``round_sweep_step_deg``, on which a sample of the cluster's points (``members``) lies
        closest (:meth:`_surface_residuals`, unrefined): up to ``round_sweep_keep`` of them,
        best first, ``round_sweep_apart_deg`` or more apart and from ``found``, each closer
        than ``found`` itself (under a few tenths of a mm of noise the right turn is among the
        first five, not always the first: the pose they turn is not refined yet)."""
        c = self.config
        if c.round_sweep_step_deg <= 0 or not len(rounds) or not len(members):
            return []
        turns = _sweep_turns(rounds[0], c.round_sweep_step_deg)
        pick = members[:: max(1, len(members) // c.round_sweep_points)]
        local = transform_points(np.linalg.inv(found.scene_from_model), scene.raw.points[pick])
        # In the model's frame each turn moves the points by its inverse: (S, N, 3) at once.
        moved = np.einsum("sji,snj->sni", turns[:, :3, :3], local[None] - turns[:, None, :3, 3])
        cost = self._model_residuals(template, moved.reshape(-1, 3)).reshape(len(turns), -1).mean(axis=1)
        angles = np.arange(len(turns)) * c.round_sweep_step_deg
        picked = [0]  # the kept turn (none) first: the others keep away from it
        for i in np.argsort(cost, kind="stable"):
            if cost[i] >= cost[0] or len(picked) > c.round_sweep_keep:
                break
            if np.abs((angles[i] - angles[picked] + 180) % 360 - 180).min() >= c.round_sweep_apart_deg:
                picked.append(int(i))
        return list(turns[picked[1:]])

    def _round_hull(self, scene: PreparedScene, template: PreparedTemplate, found: Found, rounds: np.ndarray) -> Segment:
        """The working points within ``inlier_m`` (widened with the noise) of the solid the
        posed template sweeps turning about its round axis (that of ``rounds``): what an
        instance that shares its cluster with others weighs its turns about that axis on. Its
        neighbours lie outside that solid, though inside its box (the twin's cluttered views,
        seeds 0-7: T-LESS part 30 beside others kept as first fitted twice off, and the T-LESS
        part 06 it leaned on then not found twice; weighed on this, all four right)."""
        pose = found.scene_from_model
        near = self._crop(scene, template, pose, Cloud(scene.points))
        margin = self.config.inlier_m * self._noise_factor(scene, template, pose)
        axis, centre = _turn_line(rounds[0])
        local = transform_points(np.linalg.inv(pose), scene.points[near])
        inside = within_round_solid(template.points, axis, centre, local, margin, self.config.voxel_m)
        members = near[inside]
        extent = float(np.linalg.norm(np.ptp(scene.points[members], axis=0))) if len(members) else 0.0
        return Segment(members, extent, frozenset({-1}), len(members))  # (its size seeds its samples)

    def _surface_residuals(
        self, scene: PreparedScene, template: PreparedTemplate, found: Found, members: np.ndarray
    ) -> np.ndarray:
        """How far each refinement-resolution scene point of ``members`` (a cluster's) lies off
        the posed template there: its squared point-to-plane distance to its nearest fine
        point, at most ``inlier_m`` squared."""
        return self._model_residuals(template, transform_points(np.linalg.inv(found.scene_from_model), scene.raw.points[members]))

    def _model_residuals(self, template: PreparedTemplate, local: np.ndarray) -> np.ndarray:
        """Model-frame points' squared point-to-plane distances to the template's nearest fine
        points, at most ``inlier_m`` squared."""
        _, nearest = self._fine_tree(template).query(local, workers=1)
        fine = self._fine(template)
        off = np.einsum("ij,ij->i", local - fine.points[nearest], fine.normals[nearest])
        return np.minimum(off**2, self.config.inlier_m**2)

    def _fit_along_rays(self, scene: PreparedScene, template: PreparedTemplate, found: Found) -> Found:
        """``found`` with its pose fitted to a single view's depth along the sensor's rays
        (rayfit.py) where the template has a mesh; kept as it is where the fitted pose is not
        verified."""
        mesh = self._ray_mesh(scene, template)
        if mesh is None:
            return found
        c = self.config
        kernels = [*c.ray_fit_kernels, *([c.ray_fit_final_kernel] if c.ray_fit_final_kernel > 0 else [])]
        pose = self._fitted_pose(scene, template, mesh, found, kernels)  # a pose kept: the last stage too
        if pose is found.scene_from_model:  # not fitted: nothing to verify again
            return found
        fitted = self._verify(scene, template, pose, lenient=found.lenient)
        return fitted if fitted is not None else found

    def _fitted_pose(
        self, scene: PreparedScene, template: PreparedTemplate, mesh: MeshRays, found: Found,
        kernels: list[float] | None = None,
    ) -> np.ndarray:
        """``found``'s pose fitted along the rays through its cluster's points (the crop's where
        it has no cluster of its own), stage by stage through ``kernels`` (``ray_fit_kernels``
        by default); its own pose where the fit turns or moves it farther than a refinement
        would (it left the part) or too few points are there."""
        c = self.config
        pose = found.scene_from_model
        if found.cluster >= 0 and found.coverage >= c.alternative_min_coverage:  # its own cluster
            members = self._raw_members(scene, self._segments(scene)[found.cluster])
        else:  # the box around it (neighbours' rays miss the model or meet it beyond the kernel)
            members = self._crop(scene, template, pose, scene.raw)
        if len(members) < c.min_inliers:
            return pose
        if len(members) > c.ray_fit_points:  # a large part's pose is as well set by a sample
            members = np.random.default_rng(0).choice(members, c.ray_fit_points, replace=False)
        sigma = scene.noise_m * self._noise_factor(scene, template, pose)
        fit = fit_along_rays(
            mesh, scene.raw.points[members], scene.viewpoint, sigma, pose,
            kernels=tuple(c.ray_fit_kernels if kernels is None else kernels), iterations=c.ray_fit_iterations,
            min_cos=c.ray_fit_min_cos,
        )  # fmt: skip
        turn = rotation_angle_deg(pose[:3, :3].T @ fit.pose[:3, :3])
        if turn > c.ray_fit_max_turn_deg or _centre_shift(pose, fit.pose, template) > c.cluster_refine_max_shift * template.diameter_m:
            return pose
        return fit.pose

    def _refine_on_segment(
        self, scene: PreparedScene, template: PreparedTemplate, pose: np.ndarray, segment: Segment,
        *, thin_backs: bool = True, from_above: bool = False,
    ) -> np.ndarray:
        """Point-to-plane ICP (Open3D's) of the segment's refinement-resolution points onto the
        template at that resolution too (scene -> model: every segment point lies on the model,
        not the reverse); ``thin_backs=False`` pairs with the working points less thin walls'
        back faces (:meth:`_pairable`), ``from_above`` (a scene with a support plane) with the
        model's faces not turned down towards the support (:meth:`_polished`)."""
        import open3d as o3d

        c = self.config
        members = self._raw_members(scene, segment)
        if len(members) < 20:
            return pose
        rng = np.random.default_rng(segment.key)
        if len(members) > c.cluster_refine_points:
            members = rng.choice(members, c.cluster_refine_points, replace=False)
        # The wider stages only bring the pose near (a sample of the points will do); the last
        # one fits it on all of them.
        few = members if len(members) <= c.cluster_refine_early_points else rng.choice(
            members, c.cluster_refine_early_points, replace=False
        )  # fmt: skip

        def o3d_target(points: np.ndarray, normals: np.ndarray) -> Any:
            target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
            target.normals = o3d.utility.Vector3dVector(normals)
            return target

        # Onto the template at the refinement voxel, as fine as the points that pair with it: at
        # the working voxel (4 mm for the twin's parts) a point near an edge pairs with a sample
        # whose plane may be the other face's (over seeds 0-15 of the bench's scenes: 413 parts
        # found, against 408 at the working voxel).
        whole = self._fine(template)

        early = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene.raw.points[few]))
        last = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene.raw.points[members]))
        reg = o3d.pipelines.registration
        model_from_scene = np.linalg.inv(pose)
        # No stage pairs within less than a few sigma of the noise: tighter, it cuts the noise's
        # tails off unevenly at a small part's edges and turns the fit (from the truth: 2-8 deg).
        floor = c.cluster_refine_noise_multiple * scene.noise_m * self._noise_factor(scene, template, pose)
        stages = [max(distance, floor) for distance in c.cluster_refine_distances_m]
        up = scene.plane[:3] if from_above else None
        target = _once(
            scene.cache, ("o3d_template", template.name, id(template)), lambda: o3d_target(whole.points, whole.normals)
        ) if thin_backs and up is None else None  # fmt: skip
        with open3d_threads(c.open3d_threads):
            for i, distance in enumerate(stages):
                source = last if i == len(stages) - 1 else early
                if not thin_backs:  # the side facing away moves with the pose (thin walls: working points)
                    side = self._pairable(scene, template, np.linalg.inv(model_from_scene), facing=False)
                    target = o3d_target(template.points[side], template.normals[side])
                elif up is not None:  # faces turned down towards the support: the pose turns them
                    seen = whole.normals @ (model_from_scene[:3, :3] @ up) >= -c.sensor_side_slack
                    seen |= seen.sum() < 20  # (a model of little else: all of it)
                    target = o3d_target(whole.points[seen], whole.normals[seen])
                result = reg.registration_icp(
                    source, target, distance, model_from_scene, reg.TransformationEstimationPointToPlane(),
                    reg.ICPConvergenceCriteria(max_iteration=c.cluster_refine_iterations),
                )  # fmt: skip
                model_from_scene = np.asarray(result.transformation)
        refined = np.linalg.inv(model_from_scene)
        # Point-to-plane pairs on a flat part leave it free to slide along its face (a tilted
        # plate slid 4 cm): a refinement that carries the part's centre that far is not one,
        # and the crop's LM-ICP (damped steps, coarse to fine: it held that plate) refines it.
        if _centre_shift(pose, refined, template) > c.cluster_refine_max_shift * template.diameter_m:
            return self._refine(scene, template, pose)
        return refined

    def _verify(
        self, scene: PreparedScene, template: PreparedTemplate, pose: np.ndarray, *, lenient: bool = False
    ) -> Found | None:
        """The instance if the refined pose is well supported and contradicts nothing.

        ``lenient``: a single view's test as a thin or far part needs it: a visible model point
        met along its ray counts as seen (its scene normals may be too noisy to agree), and one
        seen through only a pixel or so past its outline does not count (see ``view_evidence``'s
        ``through_spread``). The instance's ``seen`` stays the strict share, so that it ranks as
        the others do.
        """
        c = self.config
        if self._sinks(scene, template, pose):  # a few hull points: before the support's queries
            return None
        widen = self._noise_factor(scene, template, pose)
        inlier_m = c.inlier_m * widen
        fitness, distance, index = self._support(scene, template, pose, inlier_m)
        supported = np.isfinite(distance)
        inliers = int(supported.sum())
        if inliers < c.min_inliers:
            return None
        moved = transform_points(pose, template.points)
        evidence = None
        if scene.viewpoint is not None:
            spread = c.see_through_spread if lenient else 1.0
            evidence = view_evidence(
                scene, moved, template.normals @ pose[:3, :3].T, 2 * inlier_m, c.voxel_m, through_spread=spread
            )
        seen, through = fitness, 0.0
        if evidence is None:
            if fitness < c.min_fitness:
                return None
        else:
            # Seen from one sensor: judged by what it could see of the posed model (an occluder
            # hides part of it: no fault of the pose), and where it saw past the model's surface.
            visible, past = evidence
            count = max(int(visible.sum()), 1)
            seen = met = float(np.count_nonzero(supported & visible)) / count
            if lenient:
                met += float(np.count_nonzero(seen_on_rays(scene, moved, visible & ~supported, inlier_m, c.voxel_m))) / count
            through = float(past.sum()) / count
            if (
                fitness < c.min_seen_fitness or visible.sum() < c.min_inliers
                or met < c.min_visible_fitness or through > c.max_see_through
            ):
                return None
        rmse = float(np.sqrt(np.mean(distance[supported] ** 2)))
        if rmse > c.max_rmse_m * widen:
            return None
        # Scene points inside the posed model (behind its surface by more than two inlier
        # distances) cannot be: a solid hides what is inside it.
        near = self._crop(scene, template, pose, Cloud(scene.points))
        local = transform_points(np.linalg.inv(pose), scene.points[near])
        d, nearest = template.tree.query(local, workers=query_workers(len(local), own_threads(c.workers)))
        signed = np.einsum("ij,ij->i", local - template.points[nearest], template.normals[nearest])
        inside = int(np.count_nonzero((signed < -2 * inlier_m) & (d > 2 * inlier_m)))
        violation = inside / max(inliers, 1)
        if violation > c.max_violation:
            return None
        support = unique_ints(index[supported])
        cluster, coverage, explained = -1, 0.0, 0.0
        if scene.labels is not None and len(support):
            owners = scene.labels[support]
            owners = owners[owners >= 0]
            if len(owners):
                label = int(np.bincount(owners).argmax())
                held = self._segments(scene)[label]  # the first segments are the clusters
                if held.extent <= self._one_object_extent(template):
                    # Share of the cluster's points on the posed template's surface.
                    local = transform_points(np.linalg.inv(pose), scene.points[held.members])
                    d, _ = self._fine_tree(template).query(local, distance_upper_bound=c.explained_m, workers=1)
                    cluster, coverage = label, float(np.mean(d <= 1.5 * inlier_m))
                    explained = float(np.mean(np.clip(1.0 - d / c.explained_m, 0.0, 1.0)))
        return Found(
            template.name,
            pose,
            float(inliers * (1.0 - violation) * (1.0 - through)),
            fitness,
            rmse,
            inliers,
            violation,
            moved.min(axis=0),
            moved.max(axis=0),
            support,
            cluster,
            coverage,
            explained,
            seen,
            through,
            evidence is not None,
            lenient and evidence is not None,
            voxel_keys(scene.points[support], c.overlap_cell_m),
            unique_ints(voxel_keys(moved, c.overlap_cell_m)),
        )


def near_symmetries(points: np.ndarray, tree: cKDTree, factor: float, count: int) -> np.ndarray:
    """Model-frame turns ``(S, 4, 4)`` (quarter and half turns about the principal axes and the
    model's own axes, through the centroid) that move 90% of the template within ``factor`` x
    its diameter of itself, closest first: poses a noisy view may confuse."""
    if count == 0 or factor <= 0 or len(points) < 10:
        return np.zeros((0, 4, 4))
    centre = points.mean(axis=0)
    diameter = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    turns, spread = [], []
    for axis in _turn_axes(points):
        for angle in (0.5 * np.pi, np.pi, 1.5 * np.pi):
            rotation = Rotation.from_rotvec(angle * axis).as_matrix()
            if any(np.trace(rotation.T @ r) > 1 + 2 * np.cos(np.radians(10)) for r in turns):
                continue
            q = _turn_spread(points, centre, tree, rotation, 2 * factor * diameter)
            if q < factor * diameter:
                turns.append(rotation)
                spread.append(q)
    return _turns_through(centre, [turns[i] for i in np.argsort(spread, kind="stable")][:count])


def round_turns(
    points: np.ndarray, tree: cKDTree, factor: float, step_deg: float, normals: np.ndarray | None = None
) -> np.ndarray:
    """Model-frame turns ``(R, 4, 4)`` every ``step_deg`` about a near-round axis that pass
    :func:`near_symmetries`' test (quarter turns left out: those are its).

    The axis is the first (principal axes, then the model's own) about which all three quarter
    turns through the centroid pass that test: a part round but for a small feature (a key, a
    slot, a notch in its rim) fits a noisy scan about as well turned by any angle about it, and
    a refinement from a quarter turn off does not turn it as far as the feature sets it (T-LESS
    part 13: 2 mm of slots inside a 4 cm cylinder). With ``normals`` the turns are about the
    line the points turn about onto themselves (:func:`_settled_axis`), not that axis.
    """
    if step_deg <= 0 or factor <= 0 or len(points) < 10:
        return np.zeros((0, 4, 4))
    centre = points.mean(axis=0)
    diameter = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))

    def passes(rotation: np.ndarray) -> bool:
        return _turn_spread(points, centre, tree, rotation, 2 * factor * diameter) < factor * diameter

    for axis in _turn_axes(points):
        if all(passes(Rotation.from_rotvec(angle * axis).as_matrix()) for angle in (0.5 * np.pi, np.pi, 1.5 * np.pi)):
            if normals is not None:
                axis, centre = _settled_axis(points, normals, axis, centre, factor * diameter)
            angles = np.radians(np.arange(step_deg, 360.0 - 1e-6, step_deg))
            turns = [Rotation.from_rotvec(a * axis).as_matrix() for a in angles if abs(np.sin(2 * a)) > 1e-6]  # not quarter turns
            return _turns_through(centre, [r for r in turns if passes(r)])
    return np.zeros((0, 4, 4))


def _settled_axis(
    points: np.ndarray, normals: np.ndarray, axis: np.ndarray, centre: np.ndarray, reach_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """The line a near-round template turns about onto itself: its points turned a quarter
    turn about ``axis`` through ``centre``, fitted back onto themselves (point-to-plane ICP,
    pairing within ``reach_m`` then half that); the fit's direction and the point of its line
    nearest ``centre``. A small feature or the sampling tips the principal axes off the round
    one (T-LESS part 13: 1.7 degrees, the data's cycloidal disc: 2.2; each fitted to 0.2), and
    turns about a tipped axis tip the part too: the round sweep's unrefined turns then miss
    the feature they are to find. As given where the fit turns less than 30 degrees (a round
    part's identity fits too: no line) or tips the axis beyond 10."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.normals = o3d.utility.Vector3dVector(normals)
    turn = _turns_through(centre, [Rotation.from_rotvec(0.5 * np.pi * axis).as_matrix()])[0]
    with open3d_threads(1):
        for distance in (reach_m, 0.5 * reach_m):
            turn = np.asarray(reg.registration_icp(
                cloud, cloud, distance, turn, reg.TransformationEstimationPointToPlane(),
                reg.ICPConvergenceCriteria(max_iteration=30),
            ).transformation)  # fmt: skip
    if rotation_angle_deg(turn[:3, :3]) < 30.0:
        return axis, centre
    fitted, point = _turn_line(turn)
    if abs(fitted @ axis) < np.cos(np.radians(10.0)):
        return axis, centre
    fitted = fitted * np.sign(fitted @ axis)
    return fitted, point + ((centre - point) @ fitted) * fitted


def _turn_axes(points: np.ndarray) -> list[np.ndarray]:
    """The axes near-symmetries are looked for about: the principal axes, then the model's own."""
    local = points - points.mean(axis=0)
    _, principal = np.linalg.eigh(local.T @ local)
    return [principal[:, i] for i in range(3)] + list(np.eye(3))


def _turn_spread(points: np.ndarray, centre: np.ndarray, tree: cKDTree, rotation: np.ndarray, reach: float) -> float:
    """How far the template turned about its centroid lies from itself: the 90% quantile of
    its points' distances to it (searched up to ``reach``)."""
    d, _ = tree.query((points - centre) @ rotation.T + centre, distance_upper_bound=reach, workers=1)
    return float(np.quantile(np.minimum(d, 1.0), 0.9))


def _turn_line(turn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The line a turn (``4 x 4``, a rotation about a line) turns about: its unit direction and
    a point on it."""
    axis = Rotation.from_matrix(turn[:3, :3]).as_rotvec()
    centre = np.linalg.lstsq(np.eye(3) - turn[:3, :3], turn[:3, 3], rcond=None)[0]
    return axis / np.linalg.norm(axis), centre


def within_round_solid(
    model: np.ndarray, axis: np.ndarray, centre: np.ndarray, points: np.ndarray, margin_m: float, step_m: float
) -> np.ndarray:
    """Which ``points`` (model frame) lie within ``margin_m`` of the solid that the ``model``'s
    points sweep turning about the line (``axis`` through ``centre``): its radius along the
    line in slices ``step_m`` thick, each the largest of those within ``margin_m`` of it."""

    def along_and_off(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        along = (p - centre) @ axis
        return along, np.linalg.norm(p - centre - np.outer(along, axis), axis=1)

    from scipy import ndimage

    along, off = along_and_off(model)
    start = along.min() - margin_m
    slices = int((along.max() + margin_m - start) // step_m) + 1
    radius = np.full(slices, -np.inf)
    np.maximum.at(radius, ((along - start) // step_m).astype(np.int64), off)
    reach = int(np.ceil(margin_m / step_m))
    radius = ndimage.maximum_filter1d(radius, 2 * reach + 1, mode="constant", cval=-np.inf)
    along, off = along_and_off(points)
    index = np.floor((along - start) / step_m).astype(np.int64)
    inside = (index >= 0) & (index < slices)
    inside[inside] = off[inside] <= radius[index[inside]] + margin_m
    return inside


def _sweep_turns(turn: np.ndarray, step_deg: float) -> np.ndarray:
    """Turns ``(S, 4, 4)`` every ``step_deg`` about the axis of ``turn`` (a turn about a line),
    the first of them none."""
    axis, centre = _turn_line(turn)
    angles = np.radians(np.arange(0.0, 360.0 - 1e-6, step_deg))
    return _turns_through(centre, list(Rotation.from_rotvec(np.outer(angles, axis)).as_matrix()))


def _turns_through(centre: np.ndarray, rotations: list[np.ndarray]) -> np.ndarray:
    """The rotations as ``(S, 4, 4)`` turns about ``centre``."""
    out = np.tile(np.eye(4), (len(rotations), 1, 1))
    for i, rotation in enumerate(rotations):
        out[i, :3, :3] = rotation
        out[i, :3, 3] = centre - rotation @ centre
    return out


def _centre_shift(before: np.ndarray, after: np.ndarray, template: PreparedTemplate) -> float:
    """How far a change of pose carries the template's reference point (its centre)."""
    return float(np.linalg.norm((after[:3, :3] - before[:3, :3]) @ template.reference + after[:3, 3] - before[:3, 3]))


def _turned_about(pose: np.ndarray, up: np.ndarray, centre: np.ndarray, turns: int) -> list[np.ndarray]:
    """``pose`` and, for ``turns`` > 1, it turned about ``up`` (scene frame) through the posed
    model ``centre`` by each multiple of 1/``turns`` of a turn."""
    out = [pose]
    at = pose[:3, :3] @ centre + pose[:3, 3]
    for i in range(1, turns):
        turn = np.eye(4)
        turn[:3, :3] = Rotation.from_rotvec(up * (2 * np.pi * i / turns)).as_matrix()
        turn[:3, 3] = at - turn[:3, :3] @ at
        out.append(turn @ pose)
    return out


def _distinct(poses: np.ndarray, count: int, apart_m: float, turn_deg: float = 18.2) -> list[np.ndarray]:
    """The first ``count`` poses (best first) that differ from the ones before them: by
    ``apart_m`` in place, or ``turn_deg`` in rotation."""
    out: list[np.ndarray] = []
    least_trace = 1 + 2 * np.cos(np.radians(turn_deg))
    for pose in poses:
        if all(np.linalg.norm(pose[:3, 3] - o[:3, 3]) > apart_m or np.trace(pose[:3, :3].T @ o[:3, :3]) < least_trace for o in out):
            out.append(pose)
        if len(out) == count:
            break
    return out


def scene_width(scene: PreparedScene, config: DetectionConfig) -> int:
    """Length of the scene's raw descriptors: 1344 with colours (and colour on), else 352."""
    return 1344 if (scene.colours is not None and config.colour) else 352


def robust_sigma(values: np.ndarray) -> float:
    """A Gaussian's sigma from 1.4826 x the median absolute deviation: parts' points among a
    plane's do not inflate it."""
    return 1.4826 * float(np.median(np.abs(values - np.median(values))))


def noise_exponent(points: np.ndarray, residuals: np.ndarray, viewpoint: np.ndarray, bins: int = 8) -> float:
    """The exponent ``k`` of ``noise ~ range**k``, fitted on a plane's points and residuals.

    The points are split by range into ``bins`` equal groups; each group's noise is a robust
    sigma of its residuals (:func:`robust_sigma`); ``k`` is the slope of log
    sigma against log range, clipped to [0, 3] (0 when too few points or ranges to tell).
    """
    if len(points) < 50 * bins:
        return 0.0
    ranges = np.linalg.norm(points - viewpoint, axis=1)
    order = np.argsort(ranges)
    groups = np.array_split(order, bins)
    r = np.array([np.median(ranges[g]) for g in groups])
    sigma = np.array([robust_sigma(residuals[g]) for g in groups])
    if r[-1] < 1.2 * r[0] or np.any(sigma <= 0):
        return 0.0
    slope = np.polyfit(np.log(r), np.log(sigma), 1)[0]
    return float(np.clip(slope, 0.0, 3.0))


def _within_outline(support: np.ndarray, plane: np.ndarray, *point_sets: np.ndarray) -> list[np.ndarray]:
    """For each set of points, how far each lies inside the outline (convex hull) of
    ``support`` once projected on ``plane`` (negative: outside it)."""
    axes = np.column_stack(plane_axes(plane[:3]))  # two in-plane directions
    try:
        outline = ConvexHull(support @ axes)  # all of them: a sample's outline falls short of the edge
    except QhullError:  # the support's points on one line: nothing lies over them
        return [np.full(len(points), -np.inf) for points in point_sets]
    edges = outline.equations  # unit outward normals: a point's signed distance to each edge
    return [-((points @ axes) @ edges[:, :2].T + edges[:, 2]).max(axis=1, initial=-np.inf) for points in point_sets]


def _support_band(signed: np.ndarray, config: DetectionConfig) -> float:
    """How far above the support its own points reach (``signed``: their heights over it): so
    many robust sigmas (``support_band_sigmas``) of those within its band below it, where no
    part reaches, between ``min_support_band_m`` and ``plane_distance_m``."""
    below = -signed[(signed < 0) & (signed > -config.plane_distance_m)]
    if config.support_band_sigmas <= 0 or len(below) < 100:
        return config.plane_distance_m
    sigma = 1.4826 * float(np.median(below))  # a half-normal's median is 0.674 sigma
    return float(np.clip(config.support_band_sigmas * sigma, config.min_support_band_m, config.plane_distance_m))


def _support_face(
    points: np.ndarray, plane: np.ndarray, inliers: np.ndarray, config: DetectionConfig
) -> tuple[np.ndarray, float, np.ndarray]:
    """The plane found turned towards what stands on it, and where the support is: ``(plane,
    depth, solid)``.

    Large layers parallel to the plane found, beyond its noisy band (``support_layer`` x its
    area, and ``support_layer_min_m2``, or more), are no parts: the table's underside when a
    mesh is sampled all round, the floor seen past the table's edge. Nothing stands on those,
    so what stands on the plane is counted without them. It is counted beyond the band: a fused
    scan's table is a few mm thick, and more of its points lie below the fit than objects above.
    ``solid`` marks the points of the layers that fill their outline (``support_fill``:
    an underside, not the floor's strips or a table's rim) and of the slab between them and the
    plane (the table's sides), which are not counted either.

    The plane found may itself be the underside or the floor. Then a solid layer on the parts'
    side holds what stands beyond it over its outline (``support_min_over``), and the support
    is the farthest such layer. ``depth`` is how far beyond the plane found the support lies
    (0: the plane itself); what lies between goes with the support.
    """
    distance, far = config.plane_distance_m, 3 * config.plane_distance_m
    signed = points @ plane[:3] + plane[3]
    least = max(
        config.support_layer * _area_cells(points[inliers], plane, config.plane_cell_m),
        config.support_layer_min_m2 / config.plane_cell_m**2,
    )
    layers, solid = np.zeros(len(points), dtype=bool), np.zeros(len(points), dtype=bool)
    faces: list[tuple[float, np.ndarray]] = []  # the solid layers: (offset, their points)
    away = np.flatnonzero(np.abs(signed) > far)
    bins = np.floor(signed[away] / (2 * distance)).astype(np.int64)
    values, counts = np.unique(bins, return_counts=True)
    for i in np.argsort(-counts, kind="stable")[:8]:  # the densest bins (a cell of a layer holds a point or more)
        if counts[i] < least:
            break
        offset = float(np.median(signed[away[bins == values[i]]]))
        on = np.abs(signed - offset) < distance
        if layers[on].any() or _area_cells(points[on], plane, config.plane_cell_m) < least:
            continue
        layers |= on
        if _fill(points[on], plane, config.support_fill_cell_m) >= config.support_fill:
            solid |= on | (signed * np.sign(offset) > 0) & (np.abs(signed) < abs(offset))  # with the slab between
            faces.append((offset, on))
    rest = ~(layers | solid)
    below, above = np.count_nonzero((signed < -far) & rest), np.count_nonzero((signed > far) & rest)
    if below == above:  # nothing that tall: what stands beyond the band at all
        below = np.count_nonzero((signed < -distance) & rest)
        above = np.count_nonzero((signed > distance) & rest)
    if below > above:
        plane, signed, faces = -plane, -signed, [(-offset, on) for offset, on in faces]
    depth = 0.0
    for offset, on in sorted((face for face in faces if face[0] > 0), key=lambda face: face[0]):
        standing = points[(signed > offset + far) & rest]
        if len(standing) and np.mean(_within_outline(points[on], plane, standing)[0] > 0) >= config.support_min_over:
            depth = offset
    return plane, depth, solid


def _fill(points: np.ndarray, plane: np.ndarray, cell_m: float) -> float:
    """How much of their outline (convex hull) on ``plane`` the points' cells of ``cell_m``
    cover: about 1 for a table top (its cells' edges reach past the outline), under half for
    faces of parts that line up across a scene."""
    try:
        hull = ConvexHull(points @ np.column_stack(plane_axes(plane[:3]))).volume  # in 2D: the area
    except QhullError:
        return 0.0
    return _area_cells(points, plane, cell_m) * cell_m**2 / max(hull, 1e-12)


def _area_cells(points: np.ndarray, plane: np.ndarray, cell_m: float) -> int:
    """How many cells of ``cell_m`` the points cover once projected onto ``plane``: its area."""
    on_plane = points - np.outer(points @ plane[:3] + plane[3], plane[:3])
    return len(unique_ints(voxel_keys(on_plane, cell_m)))


class _PlaneGrid:
    """Cells of ``cell_m`` on a plane (in its :func:`plane_axes`), over the outline of the
    points it is made of."""

    def __init__(self, points: np.ndarray, plane: np.ndarray, cell_m: float) -> None:
        self.axes, self.cell_m = np.stack(plane_axes(plane[:3]), axis=1), cell_m
        grid = np.floor(points @ self.axes / cell_m)
        self.origin = grid.min(axis=0)
        self.shape = tuple((grid.max(axis=0) - self.origin + 1).astype(np.int64))

    def cells(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The points' cells ``(rows, columns)``, and which points fall on the grid."""
        ij = (np.floor(points @ self.axes / self.cell_m) - self.origin).astype(np.int64)
        inside = np.all((ij >= 0) & (ij < self.shape), axis=1)
        return ij[inside].T, inside

    def index(self, points: np.ndarray) -> np.ndarray:
        """The flat index of each point's cell (``-1`` off the grid)."""
        ij, inside = self.cells(points)
        flat = np.full(len(points), -1, dtype=np.int64)
        flat[inside] = np.ravel_multi_index(tuple(ij), self.shape)
        return flat

    def tally(self, points: np.ndarray) -> np.ndarray:
        """How many of the points fall in each cell."""
        flat = self.index(points)
        return np.bincount(flat[flat >= 0], minlength=int(np.prod(self.shape))).reshape(self.shape)

    def test(self, cells: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """Whether points fall in the marked ``cells`` (a boolean grid)."""

        def test(points: np.ndarray) -> np.ndarray:
            ij, inside = self.cells(points)
            out = np.zeros(len(points), dtype=bool)
            out[inside] = cells[tuple(ij)]
            return out

        return test


def _flat_parts(
    layer: np.ndarray, above: np.ndarray, plane: np.ndarray, cell_m: float, filled: float, contrast: float,
    largest: float,
) -> Callable[[np.ndarray], np.ndarray]:
    """Where a layer parallel to the support (its points ``layer``) is a flat part lying in its
    band, as a test of points: on the support's grid of ``cell_m``, in a connected patch of at
    most ``largest`` cells that the layer fills as a surface does (``filled`` points or more, and
    ``contrast`` x its typical cell: a fused scan's noise tail is denser), holding more of the
    layer than of the points above it (``above``: a taller part's foot has its body over it).
    None where most of the layer's cells are that full: it is a surface throughout (a fused
    scan's drifted copy of the support), not a noise tail; a larger patch is a piece of such
    a copy."""
    from scipy import ndimage

    grid = _PlaneGrid(layer, plane, cell_m)
    counts = grid.tally(layer)
    typical = float(np.median(counts[counts > 0]))
    if typical >= filled:
        return lambda points: np.zeros(len(points), dtype=bool)
    patches, count = ndimage.label(counts >= max(filled, contrast * typical), structure=np.ones((3, 3)))
    label = patches.ravel()
    flat = np.bincount(label, counts.ravel(), count + 1) > np.bincount(label, grid.tally(above).ravel(), count + 1)
    flat &= np.bincount(label, minlength=count + 1) <= largest
    flat[0] = False  # the cells outside every patch
    return grid.test(flat[patches])


def _thin_parts(
    points: np.ndarray, lift: np.ndarray, plane: np.ndarray, band: float, largest: float, config: DetectionConfig
) -> Callable[[np.ndarray], np.ndarray]:
    """Where parts thinner than the support's band lie on it, as a test of points (``lift``:
    their heights over it): on the support's grid of ``thin_cell_m``, in a connected patch of
    ``thin_min_cells`` to ``largest`` cells whose points lie ``thin_raised_m`` or more above the
    support (their median), and ``thin_evidence`` standard errors of it (the support's noise
    averages out over a cell), with nothing standing beyond 3 x ``plane_distance_m`` over them,
    and more of their points in the band than above it (a taller part's foot has its body over
    it); taken one cell wider, as far down as ``min_support_band_m``."""
    from scipy import ndimage

    c = config
    far = 3 * c.plane_distance_m
    near = np.abs(lift) <= far
    if np.count_nonzero(near) < 3:
        return lambda p: np.zeros(len(p), dtype=bool)
    grid = _PlaneGrid(points[near], plane, c.thin_cell_m)
    cell, heights = grid.index(points[near]), lift[near]
    size = int(np.prod(grid.shape))

    def tally(which: np.ndarray) -> np.ndarray:
        return np.bincount(cell[which], minlength=size)

    counts, tall = tally(slice(None)), grid.tally(points[lift > far]).ravel()
    # Medians (costly) only where one can reach thin_raised_m: half the points or more that high.
    maybe = (counts >= c.thin_min_points) & (2 * tally(heights >= c.thin_raised_m) >= counts) & (tall == 0)
    pick = maybe[cell]
    cells = np.unique(cell[pick])
    median, spread = np.zeros(size), np.zeros(size)
    if len(cells):
        median[cells] = ndimage.median(heights[pick], cell[pick], cells)
        spread[cells] = 1.4826 * ndimage.median(np.abs(heights[pick] - median[cell[pick]]), cell[pick], cells)
    error = 1.2533 * spread / np.sqrt(np.maximum(counts, 1))  # a median's standard error
    raised = maybe & (median >= c.thin_raised_m) & (median >= c.thin_evidence * error)
    patches, count = ndimage.label(raised.reshape(grid.shape), structure=np.ones((3, 3)))
    label = patches.ravel()
    in_band = tally((heights > c.thin_raised_m) & (heights <= band))
    over = tally(heights > band) + tall
    area = np.bincount(label, minlength=count + 1)
    thin = (area >= c.thin_min_cells) & (area <= largest)
    thin &= np.bincount(label, in_band, count + 1) >= np.bincount(label, over, count + 1)
    thin[0] = False  # the cells outside every patch
    inside = grid.test(ndimage.binary_dilation(thin[patches], structure=np.ones((3, 3))))
    return lambda p: inside(p) & (p @ plane[:3] + plane[3] > c.min_support_band_m)


def view_evidence(
    scene: PreparedScene, moved: np.ndarray, moved_normals: np.ndarray, margin_m: float, ray_m: float,
    *, through_spread: float = 1.0,
) -> tuple[np.ndarray, np.ndarray] | None:
    """For posed model points seen from the scene's viewpoint: (visible, seen through), boolean.

    Visible: facing the sensor, and the scene has points along its ray, none of them in
    front of it by more than ``margin_m`` (so an occluder or the object's own other side does
    not hide it). Seen through: visible, and every scene point on its ray lies behind it by
    more than ``margin_m``: the sensor saw past where the model's surface would be. With
    ``through_spread`` > 1, only if that holds of every ray within that many times the angle
    as well; a point it fails for is neither (the stereo matcher leaves an object's outline
    without depth, so a pose a pixel off there would look seen through).
    """
    if scene.viewpoint is None or scene.rays is None:
        return None
    offsets = moved - scene.viewpoint
    distance = np.linalg.norm(offsets, axis=1)
    facing = np.einsum("ij,ij->i", moved_normals, -offsets) > 0.1 * distance
    visible = np.zeros(len(moved), dtype=bool)
    through = np.zeros(len(moved), dtype=bool)
    if not facing.any():
        return visible, through
    at = np.flatnonzero(facing)
    angle = ray_m / float(np.median(distance[at]))
    mine = distance[at]
    r = _ranges_on_rays(scene, offsets[at] / mine[:, None], angle, 8)
    any_found = np.isfinite(r).any(axis=1)
    nearest = r.min(axis=1)
    visible[at] = any_found & (nearest >= mine - margin_m)
    through[at] = any_found & (nearest > mine + margin_m)
    if through_spread > 1 and through.any():
        past = np.flatnonzero(through)
        wide = _ranges_on_rays(scene, offsets[past] / distance[past, None], through_spread * angle, 32)
        outline = (wide <= distance[past, None] + margin_m).any(axis=1)
        through[past[outline]] = False
        visible[past[outline]] = False
    return visible, through


def seen_on_rays(scene: PreparedScene, moved: np.ndarray, visible: np.ndarray, tolerance_m: float, ray_m: float) -> np.ndarray:
    """Which of the ``visible`` posed model points the sensor saw where the model puts them: a
    scene ray within the angle ends within ``tolerance_m`` of the point. Along the rays, no
    normals: a thin or far part's normals are too noisy to agree with the model's."""
    out = np.zeros(len(moved), dtype=bool)
    at = np.flatnonzero(visible)
    if not len(at) or scene.viewpoint is None or scene.rays is None:
        return out
    offsets = moved[at] - scene.viewpoint
    distance = np.linalg.norm(offsets, axis=1)
    r = _ranges_on_rays(scene, offsets / distance[:, None], ray_m / float(np.median(distance)), 8)
    out[at] = (np.abs(r - distance[:, None]) <= tolerance_m).any(axis=1)
    return out


def _ranges_on_rays(scene: PreparedScene, rays: np.ndarray, angle: float, count: int) -> np.ndarray:
    """``(N, count)`` ranges of the scene points whose rays lie within ``angle`` of each unit
    ray (inf where fewer do)."""
    tree, ranges = scene.rays
    d, index = tree.query(rays, k=count, distance_upper_bound=angle, workers=1)
    return np.where(np.isfinite(d), ranges[np.minimum(index, len(ranges) - 1)], np.inf)
