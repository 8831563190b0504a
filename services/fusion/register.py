"""Fine alignment: our own Levenberg-Marquardt coloured ICP (Park, Zhou and Koltun 2017).

For a source point ``p`` (moved by the current estimate ``T``) and its nearest target point ``q``
with unit normal ``n``, intensity ``C(q)`` and tangent-plane intensity gradient ``d`` (``d . n = 0``)::

    r_G = (T p - q) . n                       point-to-plane distance (F_G)
    r_C = C(q) + d . (u - q) - C(p)           continuous colour on q's tangent plane (F_C),
                                              u = T p projected on that plane, so d . (u - q)
                                              = d . (T p - q) because d lies in the plane
    F   = sigma * sum r_G^2 + (1 - sigma) * sum r_C^2

With a left perturbation ``T <- exp(xi) T``, ``xi = (omega, t)``, the Jacobians are
``J_G = [(T p) x n, n]`` and ``J_C = [(T p) x d, d]``. Each iteration finds correspondences, builds
the 6x6 normal equations ``H = J^T W J``, ``g = J^T W r`` (``W`` holds sigma and the robust
kernel's weights) and takes damped steps ``(H + mu I) xi = -g`` with Nielsen's rule for ``mu``:
a step with gain ratio ``rho > 0`` is taken and ``mu *= max(1/3, 1 - (2 rho - 1)^3)``, otherwise
``mu *= nu; nu *= 2`` and the step is retried on the same correspondences.

Where the target's colour carries no information (a texture-less surface: the intensity barely
changes from one voxel to the next) the colour term only adds noise and can pull a good initial
pose away, so such a target is registered on geometry alone (``sigma = 1``). A result that moves
much farther than the correspondence distance or loses fitness against its own start is redone
on geometry alone as well and the better fit is kept. The other way round, a texture-less fit whose
geometry leaves a direction (nearly) free (a table seen from above turns about its normal and
slides along it) is redone with the colour term: the few colour edges such a view has are all
that pin those directions. Every result says which path it took.

With a :class:`PosePrior` (the robot's forward kinematics) the objective gets the prior's
Gaussian term ``s^2/2 * e^T Lambda e``, ``e`` = (rotation vector of ``R R_prior^T``, camera
centre minus the prior's), ``Lambda`` the prior's information and ``s^2`` the robust variance of
the point-to-plane residuals (which puts both terms in the same units): a maximum a posteriori
pose. Where the points pin the pose down the prior weighs nothing; along directions the
geometry leaves free (a floor and a wall: sliding along both) it holds the pose.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from .cloud import Cloud, transform_points
from .config import RegistrationConfig
from .normals import (
    adaptive_normals,
    estimate_normals,
    neighbours,
    normals_and_variation,
    solve_symmetric_3x3,
)
from .preprocess import query_workers
from .voxelize import voxel_down_sample

__all__ = [
    "ColouredICP",
    "PosePrior",
    "RegistrationResult",
    "Scale",
    "Target",
    "TargetPyramid",
    "colour_gradients",
    "get_registration",
    "prepare_target",
    "se3_exp",
    "thinned",
    "with_gradients",
]


# Damping growth (2^k after k refused steps in a row) past which LM stops at the current pose.
_MAX_RETRY_GROWTH = 2.0**24


@dataclass(frozen=True, slots=True)
class Scale:
    """One level of the coarse-to-fine schedule."""

    voxel_m: float
    max_iterations: int
    correspondence_factor: float | None = None  # x voxel = max pair distance (None: the ICP's)


@dataclass(frozen=True, slots=True)
class Target:
    """A cloud made ready to be registered against at one voxel scale."""

    points: np.ndarray
    normals: np.ndarray
    intensity: np.ndarray
    gradients: np.ndarray  # (N, 3), tangent to the surface
    tree: cKDTree
    voxel_m: float
    texture: float  # median intensity change across one voxel
    colour_informative: bool
    packed: np.ndarray | None = None  # (N, 10) points, normals, gradients, intensity: one gather

    def __len__(self) -> int:
        return len(self.points)

    def gathered(self, index: np.ndarray) -> np.ndarray:
        """(M, 10) rows of points, normals, gradients and intensity at ``index``."""
        packed = self.packed if self.packed is not None else _pack(self.points, self.normals, self.gradients, self.intensity)
        return packed[index]


def _pack(points: np.ndarray, normals: np.ndarray, gradients: np.ndarray, intensity: np.ndarray) -> np.ndarray:
    packed = np.empty((len(points), 10))
    packed[:, 0:3] = points
    packed[:, 3:6] = normals
    packed[:, 6:9] = gradients
    packed[:, 9] = intensity
    return packed


@dataclass(frozen=True, slots=True)
class RegistrationResult:
    """The estimate and how it was reached."""

    target_from_source: np.ndarray
    fitness: float  # share of source points with a correspondence within the finest distance
    inlier_rmse_m: float  # RMS distance of those correspondences
    iterations: int  # LM iterations over all scales (taken and retried steps)
    condition_number: float  # of the last undamped normal equations (6x6)
    path: str  # "coloured", "geometric:textureless", "coloured>geometric:fallback", ...
    converged: bool


@dataclass(frozen=True, slots=True)
class PosePrior:
    """A Gaussian prior on ``target_from_source``: standard deviation per axis of the camera
    centre (metres) and of the rotation (radians).

    ``data_points``: how many independent residuals the registration's points are worth against
    the prior (None: every point is one). Their errors are correlated (a model that drifted, the
    sampling of a voxel grid), so counting each as independent makes the data look thousands of
    times surer than it is: on a scene that pins the pose down poorly (a table with a few parts)
    the registration then walks away from a good prior frame after frame.
    """

    pose: np.ndarray
    sigma_m: float
    sigma_rad: float
    data_points: float | None = None

    def residual(self, pose: np.ndarray) -> np.ndarray:
        """``e`` = (rotation vector of ``R R_prior^T``, ``t - t_prior``), (6,)."""
        return np.concatenate([rotation_vector(pose[:3, :3] @ self.pose[:3, :3].T), pose[:3, 3] - self.pose[:3, 3]])

    def information(self) -> np.ndarray:
        return np.diag([self.sigma_rad**-2] * 3 + [self.sigma_m**-2] * 3)

    def normal_equations(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(J^T Lambda J, J^T Lambda e, e)`` for the left increment ``exp(xi) pose``:
        ``de_r/domega = I``, ``de_t/domega = -[t]x``, ``de_t/dt = I`` (small ``e``)."""
        e = self.residual(pose)
        t = pose[:3, 3]
        jac = np.eye(6)
        jac[3:, :3] = -np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
        info = self.information()
        return jac.T @ info @ jac, jac.T @ info @ e, e


def rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """Axis times angle of a rotation matrix (the SO(3) logarithm)."""
    cos = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos))
    skew = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
    if theta < 1e-6:
        return 0.5 * skew
    if np.pi - theta < 1e-6:  # half a turn: the axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(rotation) + 1.0) / 2.0, 0.0))
        return theta * axis
    return theta / (2.0 * np.sin(theta)) * skew


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """4x4 transform of the increment ``xi = (omega, t)``: rotation by Rodrigues, then translation."""
    omega, t = xi[:3], xi[3:]
    theta = float(np.linalg.norm(omega))
    out = np.eye(4)
    if theta > 1e-12:
        k = omega / theta
        kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        out[:3, :3] = np.eye(3) + np.sin(theta) * kx + (1.0 - np.cos(theta)) * (kx @ kx)
    out[:3, 3] = t
    return out


def colour_gradients(
    points: np.ndarray,
    normals: np.ndarray,
    values: np.ndarray,
    index: np.ndarray,
    *,
    rows: np.ndarray | None = None,
) -> np.ndarray:
    """Per-point gradient ``d`` of ``values`` on each point's tangent plane, from its neighbours.

    Least squares over the neighbours ``j`` of ``q``: ``values_j - values_q ~ d . P(q_j - q)``,
    ``P`` the projection on the tangent plane, with ``d . n = 0`` enforced by a weighted row
    (as Park et al. do), solved in closed form per point. ``rows`` limits it to those points
    (their gradients, in that order); ``index`` then lists the neighbours of those rows alone.
    """
    centres, own = points, values
    if rows is not None:
        centres, normals, own = points[rows], normals[rows], values[rows]
    nx, ny, nz = normals[:, 0:1], normals[:, 1:2], normals[:, 2:3]
    ox, oy, oz = (points[:, axis][index] - centres[:, axis : axis + 1] for axis in range(3))
    along = ox * nx + oy * ny + oz * nz
    ox, oy, oz = ox - along * nx, oy - along * ny, oz - along * nz  # on the tangent plane
    delta = values[index] - own[:, None]
    dot = lambda a, b: np.einsum("ij,ij->i", a, b)  # noqa: E731
    xx, yy, zz = dot(ox, ox), dot(oy, oy), dot(oz, oz)
    xy, xz, yz = dot(ox, oy), dot(ox, oz), dot(oy, oz)
    weight = xx + yy + zz + 1e-12  # the constraint row's weight, on the data's scale
    n0, n1, n2 = normals[:, 0], normals[:, 1], normals[:, 2]
    entries = (
        xx + weight * n0 * n0 + 1e-12,
        yy + weight * n1 * n1 + 1e-12,
        zz + weight * n2 * n2 + 1e-12,
        xy + weight * n0 * n1,
        xz + weight * n0 * n2,
        yz + weight * n1 * n2,
    )
    rhs = np.stack([dot(ox, delta), dot(oy, delta), dot(oz, delta)], axis=1)
    gradients = solve_symmetric_3x3(entries, rhs)
    # Remove what the soft constraint left along the normal.
    gradients -= np.einsum("ni,ni->n", gradients, normals)[:, None] * normals
    return gradients


def prepare_target(
    cloud: Cloud,
    *,
    voxel_m: float,
    knn: int = 20,
    normal_radius_factor: float = 2.0,
    texture_threshold: float = 0.006,
    downsample: bool = True,
    wide_voxel_factor: float = 0.0,
    wide_radius_factor: float = 4.0,
    texture_sample: int | None = None,
    with_gradients: bool = True,
) -> Target:
    """Down-sample ``cloud`` to ``voxel_m`` and compute normals, intensity and colour gradients.

    Normals kept in ``cloud`` (e.g. a model's) are reused; else they are estimated and oriented
    towards ``cloud.viewpoint``. ``texture_threshold`` is the median intensity change across one
    voxel below which the colour term is considered uninformative, tested on ``texture_sample``
    points first (None: all) so that a texture-less target skips the full gradient fit;
    ``with_gradients`` False skips it outright (a level of a pyramid whose finest level is
    texture-less: the colour term is off at every scale). ``wide_voxel_factor`` > 0 estimates new
    normals by :func:`telepick.fusion.normals.adaptive_normals`, the wide fit from ``knn``
    neighbours within ``wide_radius_factor`` voxels on a copy at ``wide_voxel_factor`` voxels.
    """
    down = voxel_down_sample(cloud, voxel_m) if downsample else cloud
    points = down.points
    tree = cKDTree(points, balanced_tree=False, compact_nodes=False)
    normals = down.normals
    radius = normal_radius_factor * voxel_m
    # Every point's neighbours only when normals are fitted or all gradients are: a target with
    # normals that fails the texture test (a coarse level, a texture-less model) needs none
    # but the sample's.
    index = neighbours(tree, points, k=knn, radius_m=radius) if normals is None else None
    if normals is None and wide_voxel_factor > 0:
        # The wide fit on a copy at coarser voxels (a few times fewer points, so a few times
        # cheaper than as many neighbours at this scale), read at each point's nearest one.
        coarse = voxel_down_sample(Cloud(points), wide_voxel_factor * voxel_m).points
        coarse_tree = cKDTree(coarse, balanced_tree=False, compact_nodes=False)
        wide_normals, wide_variation = normals_and_variation(
            coarse, neighbours(coarse_tree, coarse, k=knn, radius_m=wide_radius_factor * voxel_m)
        )
        _, nearest = coarse_tree.query(points, workers=query_workers(len(points)))
        normals = adaptive_normals(
            normals_and_variation(points, index), (wide_normals[nearest], wide_variation[nearest]), points,
            viewpoint=down.viewpoint,
        )
    if normals is None:
        normals = estimate_normals(points, index, viewpoint=down.viewpoint)
    values = down.intensity()
    gradients = np.zeros_like(points)
    texture = 0.0
    if down.colours is not None and with_gradients:
        # The texture test on a fixed sub-sample first: a texture-less target (sigma = 1)
        # never reads its gradients, so they are computed for every point only when needed.
        sample = None
        if texture_sample and len(points) > texture_sample:
            sample = np.random.default_rng(0).choice(len(points), texture_sample, replace=False)
            near = index[sample] if index is not None else neighbours(
                tree, points[sample], k=knn, radius_m=radius, self_index=sample
            )
            texture = _texture(colour_gradients(points, normals, values, near, rows=sample), voxel_m)
        if sample is None or texture >= texture_threshold:
            if index is None:
                index = neighbours(tree, points, k=knn, radius_m=radius)
            gradients = colour_gradients(points, normals, values, index)
            texture = _texture(gradients, voxel_m)
    return Target(
        points, normals, values, gradients, tree, voxel_m, texture, texture >= texture_threshold,
        _pack(points, normals, gradients, values),
    )


def with_gradients(target: Target, *, knn: int, radius_m: float) -> Target:
    """``target`` with every point's colour gradient (a texture-less one skipped them)."""
    if target.gradients.any():
        return target
    index = neighbours(target.tree, target.points, k=knn, radius_m=radius_m)
    gradients = colour_gradients(target.points, target.normals, target.intensity, index)
    packed = _pack(target.points, target.normals, gradients, target.intensity)
    return replace(target, gradients=gradients, packed=packed)


def thinned(cloud: Cloud, max_points: int | None) -> Cloud:
    """A fixed-seed random pick of about ``max_points`` of ``cloud`` (None: all of it).

    A full-resolution frame holds tens of pixels per finest voxel; voxel averaging needs a
    handful, and every point costs the same in the voxel sort. Random, not every k-th point:
    a regular pick of the valid pixels aliases with the holes of a depth image, which moves
    the voxel centroids of one frame against the next's (0.7 mm on a synthetic sequence).
    """
    if not max_points or len(cloud) <= max_points:
        return cloud
    return cloud.select(np.random.default_rng(0).random(len(cloud)) < max_points / len(cloud))


def _texture(gradients: np.ndarray, voxel_m: float) -> float:
    """Median intensity change across one voxel."""
    return float(np.median(np.linalg.norm(gradients, axis=1))) * voxel_m


class TargetPyramid(Sequence[Target]):
    """The prepared targets of one cloud, coarsest first, each level built when first asked for.

    Levels are built from the finest up (each from the one below it, as
    :meth:`ColouredICP.prepare_targets` does), so a registration that runs only the finest
    scales never pays for the coarse ones. A pyramid can be kept and reused for many sources.
    """

    def __init__(self, icp: ColouredICP, cloud: Cloud, *, normal_radius_factor: float | None = None) -> None:
        self.cloud = cloud
        self._icp = icp
        self._radius_factor = normal_radius_factor  # None: the ICP's
        self._voxels = sorted((s.voxel_m for s in icp.scales), reverse=True)  # coarsest first
        self._levels: dict[int, Target] = {}

    def __len__(self) -> int:
        return len(self._voxels)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        i = range(len(self))[i]
        if i not in self._levels:
            finer = len(self) - 1 if i == len(self) - 1 else i + 1
            if finer != i:
                self[finer]  # noqa: B018 - builds the finer level first
            if finer == i:
                level = thinned(self.cloud, self._icp.max_input_points)
                with_gradients = True
            else:
                below = self._levels[finer]
                level = Cloud(below.points, _colours_of(self.cloud, below), below.normals, self.cloud.viewpoint)
                with_gradients = self._levels[len(self) - 1].colour_informative
            self._levels[i] = self._icp._prepare(
                level, self._voxels[i], with_gradients=with_gradients, normal_radius_factor=self._radius_factor
            )
        return self._levels[i]

    @property
    def built(self) -> int:
        """How many levels have been prepared so far."""
        return len(self._levels)


class ColouredICP:
    """Coarse-to-fine LM coloured ICP of a source cloud against prepared targets.

    Parameters are explicit (no config object): ``sigma`` weighs geometry against colour; with
    ``adaptive_sigma`` it is instead set at every iteration from the residuals' robust spreads
    ``s_G``, ``s_C`` as ``s_C^2 / (s_C^2 + colour_confidence * s_G^2)`` (inverse-variance
    weighting, colour trusted ``colour_confidence`` times more than its spread says),
    ``correspondence_factor`` times a scale's voxel is the largest correspondence distance,
    ``kernel_factor`` times that distance is the Huber threshold of the geometric residual
    (``colour_kernel`` of the colour residual; 0 disables a kernel), ``max_source_points``
    sub-samples the source at each scale, ``lm_tau`` starts the damping at ``tau * max(diag H)``,
    and a scale is done when a step moves the points by less than ``convergence_factor`` voxels
    (``|t| + r |omega|``, ``r`` the source's RMS radius). A texture-less fit whose normal
    equations' condition number exceeds ``degenerate_condition`` (0: never) is redone with colour;
    the remaining options are those of :class:`telepick.fusion.config.RegistrationConfig`.
    """

    def __init__(
        self,
        *,
        scales: Sequence[Scale],
        sigma: float = 0.968,
        adaptive_sigma: bool = True,
        colour_confidence: float = 1.0,
        correspondence_factor: float = 1.5,
        kernel_factor: float = 0.5,
        colour_kernel: float = 0.1,
        lm_tau: float = 1e-4,
        convergence_factor: float = 0.02,
        max_source_points: int = 10000,
        knn: int = 10,
        normal_radius_factor: float = 2.0,
        texture_threshold: float = 0.006,
        fallback_motion_factor: float = 3.0,
        fallback_fitness_drop: float = 0.1,
        degeneracy_ratio: float = 0.0,
        degenerate_condition: float = 0.0,
        release_iterations: int = 0,
        wide_voxel_factor: float = 0.0,
        wide_radius_factor: float = 4.0,
        texture_sample: int | None = None,
        max_input_points: int | None = None,
    ) -> None:
        if not 0.0 <= sigma <= 1.0:
            raise ValueError(f"sigma must lie in [0, 1], got {sigma}")
        if not scales:
            raise ValueError("at least one scale is needed")
        self.scales = list(scales)
        self.sigma = sigma
        self.adaptive_sigma = adaptive_sigma
        self.colour_confidence = colour_confidence
        self.correspondence_factor = correspondence_factor
        self.kernel_factor = kernel_factor
        self.colour_kernel = colour_kernel
        self.lm_tau = lm_tau
        self.convergence_factor = convergence_factor
        self.max_source_points = max_source_points
        self.knn = knn
        self.normal_radius_factor = normal_radius_factor
        self.texture_threshold = texture_threshold
        self.fallback_motion_factor = fallback_motion_factor
        self.fallback_fitness_drop = fallback_fitness_drop
        self.degeneracy_ratio = degeneracy_ratio
        self.degenerate_condition = degenerate_condition
        self.release_iterations = release_iterations
        self.wide_voxel_factor = wide_voxel_factor
        self.wide_radius_factor = wide_radius_factor
        self.texture_sample = texture_sample
        self.max_input_points = max_input_points

    # Public interface -----------------------------------------------------------------------
    def prepare_targets(self, cloud: Cloud) -> list[Target]:
        """The target pyramid of ``cloud``, coarsest first; each level from the finer one."""
        return list(TargetPyramid(self, cloud))

    def pyramid(self, cloud: Cloud, *, normal_radius_factor: float | None = None) -> TargetPyramid:
        """The target pyramid of ``cloud``, levels prepared on first use (keep it to reuse it).

        ``normal_radius_factor`` replaces the ICP's neighbour radius (x voxel) of the normals and
        colour gradients, for a cloud sparser than a voxel grid (a fused model).
        """
        return TargetPyramid(self, cloud, normal_radius_factor=normal_radius_factor)

    def prepare_sources(
        self, cloud: Cloud, *, max_points: int | None = None, voxel_m: float | None = None
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """(points, intensity) of ``cloud`` at each scale, coarsest first, sub-sampled to at most
        ``max_points`` (default ``max_source_points``) by a fixed-seed random pick.

        ``voxel_m`` down-samples every level to at least that voxel instead of the scale's own
        (coarser source voxels average more pixels: fewer, less noisy points).
        """
        limit = self.max_source_points if max_points is None else max_points
        levels: list[tuple[np.ndarray, np.ndarray]] = []
        level = thinned(cloud, self.max_input_points)
        for scale in sorted(self.scales, key=lambda s: s.voxel_m):
            level = voxel_down_sample(level, max(scale.voxel_m, voxel_m or 0.0))
            points, values = level.points, level.intensity()
            if len(points) > limit:
                pick = np.random.default_rng(0).choice(len(points), limit, replace=False)
                points, values = points[pick], values[pick]
            levels.append((points, values))
        return levels[::-1]

    def max_distance(self, voxel_m: float, *, geometric: bool = True) -> float:
        """The correspondence distance of the scale with voxel ``voxel_m``."""
        scale = next((s for s in self.scales if s.voxel_m == voxel_m), None)
        return self._pair_factor(scale, geometric=geometric) * voxel_m

    def fitness(self, points: np.ndarray, target: Target, pose: np.ndarray) -> float:
        """Share of ``points`` moved by ``pose`` with a target point within the scale's distance."""
        return self._fit(points, target, pose)[0]

    def register(
        self, source: Cloud, target: Cloud | Sequence[Target], initial: np.ndarray | None = None
    ) -> RegistrationResult:
        """``target_from_source`` that aligns ``source`` to ``target`` (a cloud or prepared pyramid)."""
        targets = self.prepare_targets(target) if isinstance(target, Cloud) else list(target)
        if len(targets) != len(self.scales):
            raise ValueError(f"{len(targets)} prepared targets for {len(self.scales)} scales")
        sources = self.prepare_sources(source)
        return self.register_prepared(sources, targets, initial)

    def register_prepared(
        self,
        sources: Sequence[tuple[np.ndarray, np.ndarray]],
        targets: Sequence[Target],
        initial: np.ndarray | None = None,
        *,
        levels: Sequence[int] | None = None,
        max_iterations: Sequence[int] | None = None,
        start_fitness: float | None = None,
        prior: PosePrior | None = None,
    ) -> RegistrationResult:
        """Register prepared source levels against prepared target levels (both coarsest first).

        ``levels`` picks the scales to run (indices, coarsest first; default all), e.g. the
        coarsest and the finest only for a start already close (a good prior);
        ``max_iterations`` caps the iterations of each picked scale.
        ``start_fitness`` is the start's fitness at the finest scale when the caller has it.
        ``prior`` adds its Gaussian term to the objective (see the module's doc).
        """
        levels = list(range(len(self.scales)) if levels is None else levels)
        if not levels or any(not 0 <= i < len(self.scales) for i in levels) or levels != sorted(set(levels)):
            raise ValueError(f"levels {levels} must be increasing indices of the {len(self.scales)} scales")
        if max_iterations is not None and len(max_iterations) != len(levels):
            raise ValueError("max_iterations needs one cap per level")
        start = np.eye(4) if initial is None else np.asarray(initial, dtype=np.float64)
        finest = targets[len(targets) - 1]
        if start_fitness is None:
            start_fitness, _ = self._fit(sources[-1][0], finest, start)
        informative = finest.colour_informative and self.sigma < 1.0
        run = dict(levels=levels, max_iterations=max_iterations, prior=prior)
        # Texture-less: nothing but geometry can pin a slide along a crease, so hold what it leaves free.
        result = self._run(sources, targets, start, use_colour=informative, hold_free=not informative, **run)
        limit = self.fallback_motion_factor * self.correspondence_factor * targets[levels[0]].voxel_m
        if not informative:
            path = "geometric:textureless" if self.sigma < 1.0 else "geometric"
            degenerate = 0 < self.degenerate_condition < result.condition_number
            if not (degenerate and self.sigma < 1.0 and prior is None and np.ptp(finest.intensity) > 0):
                return _with_path(result, path)
            # The geometry leaves a direction (nearly) free: the faint colour is all that pins it.
            coloured = [with_gradients(t, knn=self.knn, radius_m=self.normal_radius_factor * t.voxel_m) for t in targets]
            rescued = self._run(sources, coloured, start, use_colour=True, **run)
            moved = float(np.linalg.norm(rescued.target_from_source[:3, 3] - result.target_from_source[:3, 3]))
            kept = moved <= limit and rescued.fitness >= result.fitness - self.fallback_fitness_drop
            return _with_path(
                rescued if kept else result,
                f"{path}>coloured:degenerate" if kept else f"{path}>coloured:rejected",
                iterations=result.iterations + rescued.iterations,
            )
        moved = float(np.linalg.norm(result.target_from_source[:3, 3] - start[:3, 3]))
        if moved > limit or result.fitness < start_fitness - self.fallback_fitness_drop:
            geometric = self._run(sources, targets, start, use_colour=False, **run)
            better = geometric.fitness >= result.fitness or moved > limit
            chosen = geometric if better else result
            return _with_path(
                chosen,
                "coloured>geometric:fallback" if better else "coloured",
                iterations=result.iterations + geometric.iterations,
            )
        return result

    # Private interface ----------------------------------------------------------------------
    def _pair_factor(self, scale: Scale | None, *, geometric: bool) -> float:
        """x voxel = the scale's pair distance: its own factor where it has one, which only the
        geometry-only path uses (with colour, the colour term's tangent-plane model wants the
        wider pairs: kitchen 30 -> 36, 10.4 mm at one voxel, 8.9 mm at 1.5)."""
        own = scale.correspondence_factor if scale is not None and geometric else None
        return own or self.correspondence_factor

    def _prepare(
        self, cloud: Cloud, voxel_m: float, *, with_gradients: bool = True, normal_radius_factor: float | None = None
    ) -> Target:
        return prepare_target(
            cloud,
            voxel_m=voxel_m,
            knn=self.knn,
            normal_radius_factor=normal_radius_factor or self.normal_radius_factor,
            texture_threshold=self.texture_threshold,
            wide_voxel_factor=self.wide_voxel_factor,
            wide_radius_factor=self.wide_radius_factor,
            texture_sample=self.texture_sample,
            with_gradients=with_gradients,
        )

    def _run(
        self,
        sources: Sequence[tuple[np.ndarray, np.ndarray]],
        targets: Sequence[Target],
        start: np.ndarray,
        *,
        use_colour: bool,
        hold_free: bool = False,
        levels: Sequence[int] | None = None,
        max_iterations: Sequence[int] | None = None,
        prior: PosePrior | None = None,
    ) -> RegistrationResult:
        sigma = self.sigma if use_colour else 1.0
        schedule = sorted(self.scales, key=lambda s: -s.voxel_m)
        pose = start.copy()
        iterations = 0
        condition = float("inf")
        converged = False
        levels = list(range(len(schedule)) if levels is None else levels)
        for k, level in enumerate(levels):
            src, src_values = sources[level]
            cap = schedule[level].max_iterations if max_iterations is None else max_iterations[k]
            factor = self._pair_factor(schedule[level], geometric=not use_colour)
            pose, used, condition, converged = self._lm(
                src, src_values, targets[level], pose, sigma=sigma, max_iterations=cap, prior=prior,
                degeneracy_ratio=self.degeneracy_ratio if hold_free else 0.0, factor=factor,
            )
            iterations += used
        if hold_free and self.release_iterations > 0 and self.degeneracy_ratio > 0 and prior is None:
            # The held directions stayed at the start, and the rotation absorbed what that cost
            # (a camera that moved along a weak direction): once at the finest scale, near the
            # solution, a few steps with nothing held let the rotation settle where the points
            # put it; the translation barely moves from there, a slide has no room to start.
            level = levels[-1]
            src, src_values = sources[level]
            factor = self._pair_factor(schedule[level], geometric=True)
            pose, used, condition, converged = self._lm(
                src, src_values, targets[level], pose, sigma=sigma, max_iterations=self.release_iterations,
                factor=factor,
            )
            iterations += used
        fitness, rmse = self._fit(sources[-1][0], targets[len(targets) - 1], pose)
        path = "coloured" if use_colour else "geometric"
        return RegistrationResult(pose, fitness, rmse, iterations, condition, path, converged)

    def _fit(self, points: np.ndarray, target: Target, pose: np.ndarray) -> tuple[float, float]:
        """Fitness and inlier RMSE of ``points`` moved by ``pose`` at the target's distance."""
        if len(points) == 0:
            return 0.0, 0.0
        distance, _ = target.tree.query(
            transform_points(pose, points),
            distance_upper_bound=self.correspondence_factor * target.voxel_m,
            workers=query_workers(len(points)),
        )
        inlier = np.isfinite(distance)
        if not inlier.any():
            return 0.0, 0.0
        return float(inlier.mean()), float(np.sqrt(np.mean(distance[inlier] ** 2)))

    def _lm(
        self,
        points: np.ndarray,
        values: np.ndarray,
        target: Target,
        pose: np.ndarray,
        *,
        sigma: float,
        max_iterations: int,
        prior: PosePrior | None = None,
        degeneracy_ratio: float = 0.0,
        factor: float | None = None,
    ) -> tuple[np.ndarray, int, float, bool]:
        """LM at one scale; returns (pose, iterations, condition number, converged)."""
        max_distance = (factor or self.correspondence_factor) * target.voxel_m
        huber_g = self.kernel_factor * max_distance
        huber_c = self.colour_kernel
        radius = float(np.sqrt(np.mean(np.sum((points - points.mean(axis=0)) ** 2, axis=1))))
        tolerance = self.convergence_factor * target.voxel_m
        mu = -1.0
        nu = 2.0
        condition = float("inf")
        iterations = 0
        while iterations < max_iterations:
            # Correspondences: nearest target point within the scale's distance.
            moved = transform_points(pose, points)
            distance, index = target.tree.query(
                moved, distance_upper_bound=max_distance, workers=query_workers(len(moved))
            )
            valid = np.flatnonzero(distance <= max_distance)  # no neighbour: distance inf
            if len(valid) < 6:
                return pose, iterations, condition, False
            p = moved[valid]
            pairs = target.gathered(index[valid])
            q, n, d, c_q = pairs[:, 0:3], pairs[:, 3:6], pairs[:, 6:9], pairs[:, 9]
            c_p = values[valid]
            # Residuals and robust (Huber) weights, fixed for the damped steps on these pairs.
            r_g, r_c = _residuals(p, q, n, d, c_q, c_p, sigma)
            if self.adaptive_sigma and r_c is not None:
                sigma = _balanced_sigma(r_g, r_c, self.colour_confidence)
            w_g = sigma * _huber_weights(r_g, huber_g)
            w_c = (1.0 - sigma) * _huber_weights(r_c, huber_c) if sigma < 1.0 else None
            # Normal equations H xi = -g of the weighted least squares.
            j_g = _jacobian(p, n)
            weighted = j_g * w_g[:, None]
            h = weighted.T @ j_g
            g = weighted.T @ r_g
            cost = 0.5 * float(np.dot(w_g, r_g * r_g))
            if w_c is not None:
                j_c = _jacobian(p, d)
                weighted = j_c * w_c[:, None]
                h += weighted.T @ j_c
                g += weighted.T @ r_c
                cost += 0.5 * float(np.dot(w_c, r_c * r_c))
            h_data = h
            condition = float(np.linalg.cond(h))  # of the data alone: how well the points constrain
            prior_scale = 0.0
            if prior is not None:
                # In the data's units: the robust variance of the point-to-plane residuals.
                prior_scale = (1.4826 * float(np.median(np.abs(r_g)))) ** 2 + 1e-12
                if prior.data_points is not None:
                    # The points' errors are not independent (the model's own drift, sampling):
                    # they count as ``data_points`` residuals, not as one each.
                    prior_scale *= max(len(valid) / prior.data_points, 1.0)
                h_p, g_p, e_p = prior.normal_equations(pose)
                h = h + prior_scale * h_p
                g = g + prior_scale * g_p
                cost += 0.5 * prior_scale * float(e_p @ prior.information() @ e_p)
            # Directions the points leave (nearly) free (a floor and a wall: sliding along both)
            # are not stepped along: they stay where the start put them instead of drifting.
            # With a prior the start is the prior, within its small error: rotations the points
            # leave free (a turn about a floor's normal) are held there too.
            basis = _constrained_basis(h_data, radius, degeneracy_ratio, rotations=prior is not None)
            if mu < 0:
                mu = self.lm_tau * float(np.max(np.diag(h)))
            # Damped steps until one lowers the cost on these correspondences (Nielsen's rule).
            accepted = False
            while iterations < max_iterations:
                iterations += 1
                try:
                    if basis is None:
                        xi = np.linalg.solve(h + mu * np.eye(6), -g)
                    else:
                        xi = basis @ np.linalg.solve(basis.T @ (h + mu * np.eye(6)) @ basis, -(basis.T @ g))
                except np.linalg.LinAlgError:
                    mu *= nu
                    nu *= 2.0
                    continue
                increment = se3_exp(xi)
                r_g_new, r_c_new = _residuals(
                    transform_points(increment, p), q, n, d, c_q, c_p, sigma
                )
                cost_new = 0.5 * float(np.dot(w_g, r_g_new * r_g_new))
                if w_c is not None:
                    cost_new += 0.5 * float(np.dot(w_c, r_c_new * r_c_new))
                if prior is not None:
                    e_new = prior.residual(increment @ pose)
                    cost_new += 0.5 * prior_scale * float(e_new @ prior.information() @ e_new)
                predicted = -float(g @ xi) - 0.5 * float(xi @ h @ xi)  # the quadratic model's decrease
                rho = (cost - cost_new) / predicted if predicted > 0 else -1.0
                if rho > 0:
                    pose = increment @ pose
                    mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                    nu = 2.0
                    accepted = True
                    break
                mu *= nu
                nu *= 2.0
                if nu > _MAX_RETRY_GROWTH:
                    # Dozens of ever shorter steps and none lowers the cost: this is the minimum
                    # (an exact fit); more would only overflow the damping.
                    return pose, iterations, condition, True
            if not accepted:
                return pose, iterations, condition, False
            if float(np.linalg.norm(xi[3:]) + radius * np.linalg.norm(xi[:3])) < tolerance:
                return pose, iterations, condition, True
        return pose, iterations, condition, False


def _constrained_basis(h: np.ndarray, radius: float, ratio: float, *, rotations: bool = False) -> np.ndarray | None:
    """(6, k) basis of the increments the normal equations ``h`` constrain, or None if all are.

    Rotations are measured by the displacement they give at the source's RMS ``radius`` (so
    that they compare with translations); an eigen-direction of that scaled ``h`` with less
    than ``ratio`` times the largest eigenvalue is left out (Zhang, Kaess and Singh 2016:
    degeneracy-aware solution remapping). ``ratio`` 0 keeps every direction. Directions that
    are mostly a rotation are left out too only with ``rotations`` (a start from a prior).
    """
    if ratio <= 0:
        return None
    scale = np.array([1.0 / max(radius, 1e-6)] * 3 + [1.0] * 3)  # xi = scale * (displacements)
    scaled = h * scale[:, None] * scale[None, :]
    values, vectors = np.linalg.eigh(scaled)
    # Without a prior only directions that are mostly a translation: a start is often several
    # degrees off, and holding a rotation there costs more than a slide along a crease does.
    translational = np.sum(vectors[3:] ** 2, axis=0) > 0.5
    keep = (values >= ratio * values[-1]) | (~translational & (not rotations))
    if keep.all() or not keep.any():
        return None
    return vectors[:, keep] * scale[:, None]


def _residuals(
    p: np.ndarray,
    q: np.ndarray,
    n: np.ndarray,
    d: np.ndarray,
    c_q: np.ndarray,
    c_p: np.ndarray,
    sigma: float,
) -> tuple[np.ndarray, np.ndarray | None]:
    diff = p - q
    r_g = np.einsum("ij,ij->i", diff, n)
    r_c = c_q + np.einsum("ij,ij->i", diff, d) - c_p if sigma < 1.0 else None
    return r_g, r_c


def _jacobian(p: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """(M, 6) rows ``[p x direction, direction]`` (the cross product written out: much faster
    than ``np.cross`` on small arrays)."""
    out = np.empty((len(p), 6))
    px, py, pz = p[:, 0], p[:, 1], p[:, 2]
    dx, dy, dz = direction[:, 0], direction[:, 1], direction[:, 2]
    np.subtract(py * dz, pz * dy, out=out[:, 0])
    np.subtract(pz * dx, px * dz, out=out[:, 1])
    np.subtract(px * dy, py * dx, out=out[:, 2])
    out[:, 3:] = direction
    return out


def _balanced_sigma(r_g: np.ndarray, r_c: np.ndarray, colour_confidence: float) -> float:
    """Inverse-variance balance of the two terms from their median absolute residuals.

    The colour spread is at least one 8-bit grey level: where most points sit on flat colour
    their residuals are exactly 0, and a spread of 0 would hand the whole weight to colour,
    leaving the depth (which colour cannot see) free.
    """
    s_g = float(np.median(np.abs(r_g))) + 1e-9
    s_c = max(float(np.median(np.abs(r_c))), 1.0 / 255.0)
    return s_c * s_c / (s_c * s_c + colour_confidence * s_g * s_g)


def _huber_weights(residuals: np.ndarray, threshold: float) -> np.ndarray:
    """IRLS weights of the Huber kernel (1 inside the threshold); all ones if it is 0."""
    if threshold <= 0:
        return np.ones_like(residuals)
    magnitude = np.abs(residuals)
    return np.where(magnitude <= threshold, 1.0, threshold / np.maximum(magnitude, 1e-300))


def _colours_of(level: Cloud, target: Target) -> np.ndarray | None:
    """Colours matching a target's points (re-derived from its intensity as grey)."""
    if level.colours is None:
        return None
    grey = np.clip(np.rint(target.intensity * 255.0), 0, 255).astype(np.uint8)
    return np.repeat(grey[:, None], 3, axis=1)


def _with_path(result: RegistrationResult, path: str, *, iterations: int | None = None) -> RegistrationResult:
    return RegistrationResult(
        result.target_from_source,
        result.fitness,
        result.inlier_rmse_m,
        result.iterations if iterations is None else iterations,
        result.condition_number,
        path,
        result.converged,
    )


def get_registration(config: RegistrationConfig) -> ColouredICP:
    """Our registration as the settings describe it."""
    return ColouredICP(
        scales=[
            Scale(v, i, config.finest_correspondence_factor if v == min(config.voxel_sizes_m) else None)
            for v, i in zip(config.voxel_sizes_m, config.max_iterations, strict=True)
        ],
        sigma=config.sigma,
        adaptive_sigma=config.adaptive_sigma,
        colour_confidence=config.colour_confidence,
        correspondence_factor=config.correspondence_factor,
        kernel_factor=config.kernel_factor,
        colour_kernel=config.colour_kernel,
        lm_tau=config.lm_tau,
        convergence_factor=config.convergence_factor,
        max_source_points=config.max_source_points,
        knn=config.knn,
        normal_radius_factor=config.normal_radius_factor,
        texture_threshold=config.texture_threshold,
        fallback_motion_factor=config.fallback_motion_factor,
        fallback_fitness_drop=config.fallback_fitness_drop,
        degeneracy_ratio=config.degeneracy_ratio,
        degenerate_condition=config.degenerate_condition,
        release_iterations=config.release_iterations,
        wide_voxel_factor=config.wide_voxel_factor,
        wide_radius_factor=config.wide_radius_factor,
        texture_sample=config.texture_sample,
        max_input_points=config.max_input_points,
    )
