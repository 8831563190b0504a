"""Fusion: every frame filtered, registered and merged into one model, in one readable method.

``Fusion.register_frame`` runs the paper's pipeline step by step; the stages are the plain
modules next to this one (``preprocess``, ``voxelize``, ``normals``, ``register``, ``coarse``,
``dedup``/``model``, ``mesh``) built from the settings by the ``get_*`` factories below.

Streaming cost is kept per frame, not per model: the frame is down-sampled once to the model
spacing and everything downstream works on that; our registration's prepared target (the model
in view: normals, colour gradients, k-d trees) is kept while the camera stays near where it was
prepared and the model has not grown much; a frame with a close prior is tracked on the finest
scale only; outlier removal and normals are computed only for the points that are new to the
model, and the model's own k-d tree is kept across frames (``dedup.GrowingIndex``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.spatial import cKDTree

from telepick.messages import FrameStats, RGBDFrame
from telepick.transforms import rotation_angle_deg

from .cloud import Cloud
from .coarse import fpfh_ransac
from .config import FusionSettings, RegistrationConfig
from .dedup import first_of_close_pairs
from .mesh import TriangleMesh, poisson_mesh, poisson_mesh_apart
from .model import Model
from .normals import estimate_normals, neighbours
from .preprocess import FrameError, check_frame, points_from_rgbd, radius_outlier_mask
from .register import ColouredICP, PosePrior, RegistrationResult, TargetPyramid
from .register import get_registration as get_coloured_icp
from .voxelize import voxel_down_sample

__all__ = ["METHODS", "Fusion", "Registration", "get_registration"]

METHODS = ("telepick", "o3d-colored", "o3d-point-to-plane", "o3d-point-to-point")

# Fewer valid points than this after filtering: nothing to register.
MIN_POINTS = 100


class Registration(Protocol):
    def register(
        self, source: Cloud, target: Cloud, initial: np.ndarray | None = None
    ) -> RegistrationResult: ...


def get_registration(method: str, config: RegistrationConfig) -> Registration:
    """Ours (``telepick``) or one of Open3D's methods, behind one interface."""
    if method == "telepick":
        return get_coloured_icp(config)
    if method in METHODS:
        from .baselines import Open3DRegistration

        return Open3DRegistration(method)
    raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")


@dataclass(slots=True)
class _PreparedTarget:
    """A target pyramid kept across frames, with what it was prepared for."""

    pyramid: TargetPyramid
    world_from_camera: np.ndarray
    generation: int  # the model's generation it was cut from
    model_points: int  # the model's size then


class Fusion:
    """Registers RGB-D frames into a bounded model of the cell (no bus: the service wraps it)."""

    def __init__(self, settings: FusionSettings, *, method: str = "telepick", use_prior: bool | None = None) -> None:
        self.settings = settings
        self.method = method
        self.use_prior = settings.stream.use_prior if use_prior is None else use_prior
        registration = settings.registration
        if settings.model.target == "model":
            floor = settings.model.min_voxel_m
            registration = registration.model_copy(
                update={"voxel_sizes_m": [max(v, floor) for v in registration.voxel_sizes_m]}
            )
        self.registration = get_registration(method, registration)
        self.model = Model(dedup_radius_m=settings.model.dedup_radius_m, max_points=settings.model.max_points)
        pre = settings.preprocess
        self._box = (
            (np.asarray(pre.workspace_min_m), np.asarray(pre.workspace_max_m))
            if pre.workspace_min_m is not None and pre.workspace_max_m is not None
            else None
        )
        self.reset()

    # Public interface -----------------------------------------------------------------------
    def reset(self) -> None:
        """Start a new model: no points, no poses."""
        self.model.reset()
        self.last_pose: np.ndarray | None = None
        self.last_delta = np.eye(4)
        self._previous: Cloud | None = None  # last frame in the world (frame-to-frame target)
        self.frames_fused = 0
        self._prepared: _PreparedTarget | None = None
        self.target_builds = 0
        self._bias: np.ndarray | None = None  # prior^-1 pose of the last frame
        self._merged_pose: np.ndarray | None = None  # camera pose (prior or registered) of the last merge

    def register_frame(self, frame: RGBDFrame) -> FrameStats:
        """Filter, register and merge one frame; a frame that cannot be used gives ``ok=False``."""
        start = time.perf_counter()
        try:
            return self._register(frame, start)
        except FrameError as error:
            return FrameStats(
                stamp_nanos=frame.stamp_nanos,
                frame_id=frame.frame_id,
                sequence=frame.sequence,
                ok=False,
                reason=str(error),
                model_points=len(self.model),
                duration_ms=(time.perf_counter() - start) * 1e3,
            )

    def mesh(self, cloud: Cloud | None = None, *, apart: bool = False) -> TriangleMesh:
        """Screened Poisson mesh of ``cloud`` (default: the model as it is now), with the mesh
        settings; ``apart`` builds it in a child process (see :func:`poisson_mesh_apart`)."""
        m = self.settings.mesh
        build = poisson_mesh_apart if apart else poisson_mesh
        return build(self.model.cloud() if cloud is None else cloud, depth=m.depth, density_quantile=m.density_quantile, scale=m.scale)

    # Private interface ----------------------------------------------------------------------
    def _register(self, frame: RGBDFrame, start: float) -> FrameStats:
        pre = self.settings.preprocess
        # Refuse frames that cannot be fused (empty, wrong size, no depth, bad prior).
        expected = (pre.expected_width, pre.expected_height) if pre.expected_width and pre.expected_height else None
        check_frame(frame, expected_size=expected)
        # Back-project the valid depth inside the depth range.
        stride = pre.pixel_stride or max(1, frame.depth.shape[1] // 320)  # 0: about 320 columns
        raw = points_from_rgbd(frame, depth_min_m=pre.depth_min_m, depth_max_m=pre.depth_max_m, pixel_stride=stride)
        if len(raw) < MIN_POINTS:
            raise FrameError(f"too few valid depth points ({len(raw)}) in [{pre.depth_min_m}, {pre.depth_max_m}] m")
        # One down-sampling to the model spacing: the registration source and the merge candidates.
        down = voxel_down_sample(raw, self.model.spacing_m)
        if len(down) < MIN_POINTS:
            raise FrameError(f"too few points ({len(down)}) after down-sampling to the model spacing")
        # Initial guess: the frame's prior, else constant velocity from the last two poses.
        guess, path = self._initial_guess(frame)
        result: RegistrationResult | None = None
        if len(self.model) == 0:
            # First frame: it defines the model (at its prior, or at the origin).
            pose, path = guess, f"{path}:first"
        elif isinstance(self.registration, ColouredICP):
            result, path = self._align(self.registration, down, raw, guess, path, frame)
            pose = result.target_from_source
        else:
            result, path = self._align_cloud(raw, guess, path, frame)
            pose = result.target_from_source
        if not np.isfinite(pose).all():
            raise FrameError("registration gave a non-finite pose")
        # Into the world, inside the workspace box, duplicate-free into the model.
        in_world = down.transformed(pose)
        # Whether the camera moved: by its prior where there is one (the robot's kinematics are
        # steadier than a registration of noisy depth), else by the registered pose.
        has_prior = self.use_prior and frame.world_from_camera is not None
        moved_by = np.asarray(frame.world_from_camera, dtype=np.float64) if has_prior else pose
        if self._moved_since_merge(moved_by):
            added = self._merge(down, in_world, pose)
            self._merged_pose = moved_by
        else:
            added, path = 0, f"{path}>still"
        self._remember(pose, in_world)
        self._bias = np.linalg.inv(frame.world_from_camera) @ pose if has_prior else None
        return FrameStats(
            stamp_nanos=frame.stamp_nanos,
            frame_id="world",
            sequence=frame.sequence,
            ok=True,
            world_from_camera=pose,
            path=path,
            fitness=result.fitness if result else 1.0,
            inlier_rmse_m=result.inlier_rmse_m if result else 0.0,
            iterations=result.iterations if result else 0,
            condition_number=(result.condition_number if result and np.isfinite(result.condition_number) else 0.0),
            points_in=len(raw),
            points_registered=added,
            model_points=len(self.model),
            duration_ms=(time.perf_counter() - start) * 1e3,
        )

    def _align(
        self, icp: ColouredICP, down: Cloud, raw: Cloud, guess: np.ndarray, path: str, frame: RGBDFrame
    ) -> tuple[RegistrationResult, str]:
        """Our registration of the down-sampled frame against the (kept) prepared target."""
        targets = self._targets(icp, guess, frame)
        if len(targets.cloud) < MIN_POINTS:
            raise FrameError(f"the model has only {len(targets.cloud)} points in view of the initial pose")
        finest = len(targets) - 1
        track = self.settings.tracking
        prior = guess if path == "prior" else None
        # Where the registration may land: around the prior times the last frame's correction of
        # its own prior (the model's drift and a hand-eye error change slowly; a failure jumps).
        centre = prior
        if prior is not None and self._bias is not None and track.carry_bias:
            centre = prior @ self._bias
        belief = None
        if prior is not None and track.prior_sigma_m is not None:
            belief = PosePrior(
                prior, track.prior_sigma_m, np.radians(track.prior_sigma_deg), data_points=track.prior_data_points
            )
        tracked: RegistrationResult | None = None
        if prior is not None and track.enabled:
            # A prior: some scales only, a coarse-voxel source, few iterations.
            sources = icp.prepare_sources(down, max_points=track.source_points, voxel_m=track.source_voxel_m)
            start_fitness = icp.fitness(sources[-1][0], targets[finest], prior)
            if start_fitness >= track.min_prior_fitness:
                chosen = list(zip(track.levels, track.max_iterations, strict=True))
                # The prior's 3-sigma displacement of the scene (the camera's error plus its
                # rotation's error at the scene's depth) against the finest scale's reach.
                depth = float(np.median(down.points[:, 2]))
                spread = 3.0 * (track.prior_sigma_m or 0.0) + 3.0 * np.radians(track.prior_sigma_deg) * depth
                geometric = not (targets[finest].colour_informative and icp.sigma < 1.0)
                within = spread <= icp.max_distance(targets[finest].voxel_m, geometric=geometric)
                if within or start_fitness < track.coarse_min_fitness:
                    # The finest level alone: the prior is inside its reach, or there is too
                    # little overlap for a coarse scale's wide correspondences (false matches).
                    chosen = chosen[-1:]
                caps = {min(level, finest): cap for level, cap in chosen}
                tracked = icp.register_prepared(
                    sources, targets, prior,
                    levels=sorted(caps),
                    max_iterations=[caps[level] for level in sorted(caps)],
                    start_fitness=start_fitness,
                    prior=belief,
                )
                good = tracked.fitness >= track.min_fitness or tracked.fitness >= start_fitness
                if good and self._believable(tracked, centre):
                    return tracked, f"{path}>tracked>{tracked.path}"
                path = f"{path}>tracked:poor"
        # Fine alignment from the guess on the full coarse-to-fine schedule.
        sources = icp.prepare_sources(down)
        result = icp.register_prepared(sources, targets, guess, prior=belief)
        path = f"{path}>{result.path}"
        # A poor fit is retried from a global alignment (FPFH + RANSAC); the better one is kept.
        if result.fitness < self.settings.coarse.min_fitness:
            coarse = self._ransac(raw, targets.cloud)
            refined = icp.register_prepared(sources, targets, coarse, prior=belief)
            if refined.fitness > result.fitness:
                result, path = refined, f"{path}>ransac>{refined.path}"
            else:
                path = f"{path}>ransac:rejected"
        if centre is not None and not self._believable(result, centre):
            # Farther from the (corrected) prior than it can be wrong: the registration failed.
            if tracked is not None and self._believable(tracked, centre):
                return tracked, f"{path}>implausible>tracked"
            fitness, rmse = icp._fit(sources[-1][0], targets[finest], centre)
            kept = RegistrationResult(centre.copy(), fitness, rmse, result.iterations, result.condition_number, "prior", False)
            return kept, f"{path}>implausible>prior"
        return result, path

    def _believable(self, result: RegistrationResult, prior: np.ndarray) -> bool:
        """Whether ``result`` corrects ``prior`` (corrected by the last frame's bias) by no more
        than the prior can be wrong."""
        track = self.settings.tracking
        correction = np.linalg.inv(prior) @ result.target_from_source
        cos = (np.trace(correction[:3, :3]) - 1.0) / 2.0
        angle = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
        return bool(np.linalg.norm(correction[:3, 3]) <= track.max_correction_m and angle <= track.max_correction_deg)

    def _align_cloud(
        self, raw: Cloud, guess: np.ndarray, path: str, frame: RGBDFrame
    ) -> tuple[RegistrationResult, str]:
        """Any other registration (Open3D's) on clouds: raw frame against the model in view."""
        if self.settings.model.target == "frame" and self._previous is not None:
            target = self._previous
        else:
            target = self._visible(guess, frame, margin_m=self.settings.model.target_margin_m)
        if len(target) < MIN_POINTS:
            raise FrameError(f"the model has only {len(target)} points in view of the initial pose")
        result = self.registration.register(raw, target, guess)
        path = f"{path}>{result.path}"
        if result.fitness < self.settings.coarse.min_fitness:
            refined = self.registration.register(raw, target, self._ransac(raw, target))
            if refined.fitness > result.fitness:
                return refined, f"{path}>ransac>{refined.path}"
            path = f"{path}>ransac:rejected"
        return result, path

    def _targets(self, icp: ColouredICP, guess: np.ndarray, frame: RGBDFrame) -> TargetPyramid:
        """The prepared target for a camera at ``guess``: the previous frame's, or the model in
        view, kept from an earlier frame while it still covers this view."""
        m = self.settings.model
        if m.target == "frame" and self._previous is not None:
            return icp.pyramid(self._previous)
        kept = self._prepared
        if kept is not None and self._still_covers(kept, guess):
            return kept.pyramid
        # Cut wider than one frame needs, so that it covers the views of the next frames too.
        pad_px = max(frame.intrinsics.fx, frame.intrinsics.fy) * np.tan(np.radians(m.target_reuse_rotation_deg))
        crop = self._visible(guess, frame, margin_m=m.target_margin_m + m.target_reuse_translation_m, pad_px=pad_px)
        if not m.target_model_normals:
            # The model's normals are one frame's narrow fit (10 neighbours at 1 cm: noisy); on the
            # model's sparse, uneven points the pairs' tangential offsets leak through that noise
            # into the point-to-plane residual as a bias (living room: 0.69 -> 0.17 mm RPE with
            # the target's own wide/narrow fit, see model.target_radius_factor).
            crop = Cloud(crop.points, crop.colours, None, crop.viewpoint)
        pyramid = icp.pyramid(crop, normal_radius_factor=m.target_radius_factor)
        self._prepared = _PreparedTarget(pyramid, guess.copy(), self.model.generation, len(self.model))
        self.target_builds += 1
        return self._prepared.pyramid

    def _still_covers(self, kept: _PreparedTarget, guess: np.ndarray) -> bool:
        m = self.settings.model
        if kept.generation != self.model.generation:
            return False
        if len(self.model) - kept.model_points > m.target_reuse_growth * max(len(kept.pyramid.cloud), 1):
            return False
        motion = np.linalg.inv(kept.world_from_camera) @ guess
        angle = rotation_angle_deg(motion)
        return bool(np.linalg.norm(motion[:3, 3]) <= m.target_reuse_translation_m and angle <= m.target_reuse_rotation_deg)

    def _visible(self, guess: np.ndarray, frame: RGBDFrame, *, margin_m: float, pad_px: float = 0.0) -> Cloud:
        pre = self.settings.preprocess
        return self.model.visible(
            guess, frame.intrinsics, depth_min_m=pre.depth_min_m, depth_max_m=pre.depth_max_m,
            margin_m=margin_m, pad_px=pad_px,
        )

    def _ransac(self, raw: Cloud, target: Cloud) -> np.ndarray:
        c = self.settings.coarse
        coarse = fpfh_ransac(
            raw, target, voxel_m=c.voxel_m, distance_factor=c.distance_factor,
            max_iterations=c.max_iterations, confidence=c.confidence,
        )
        return coarse.target_from_source

    def _merge(self, down: Cloud, in_world: Cloud, pose: np.ndarray) -> int:
        """Add the frame's new points: inside the box, no model point within the spacing, not a
        flying pixel (radius outlier test against the whole frame), no closer than the spacing to
        another new one; normals (from the frame's neighbours) only for the points added."""
        pre = self.settings.preprocess
        cfg = self.settings.registration
        spacing = self.model.spacing_m
        candidates = np.arange(len(in_world))
        if self._box is not None:
            p = in_world.points
            candidates = np.flatnonzero(np.all((p >= self._box[0]) & (p <= self._box[1]), axis=1))
        candidates = candidates[self.model.novel(in_world.points[candidates])]
        if len(candidates) == 0:
            return 0
        tree = cKDTree(down.points, balanced_tree=False, compact_nodes=False)
        inlier = radius_outlier_mask(
            tree, down.points[candidates], radius_m=pre.outlier_radius_m, min_neighbours=pre.outlier_min_neighbours
        )
        candidates = candidates[inlier]
        candidates = candidates[first_of_close_pairs(in_world.points[candidates], spacing)]
        if len(candidates) == 0:
            return 0
        at = down.points[candidates]
        index = neighbours(tree, at, k=cfg.knn, radius_m=cfg.normal_radius_factor * spacing, self_index=candidates)
        normals = estimate_normals(down.points, index, viewpoint=np.zeros(3), centres=at) @ pose[:3, :3].T
        colours = None if in_world.colours is None else in_world.colours[candidates]
        return self.model.append(Cloud(in_world.points[candidates], colours, normals))

    def _moved_since_merge(self, pose: np.ndarray) -> bool:
        last = self._merged_pose
        if last is None:
            return True
        m = self.settings.model
        delta = np.linalg.inv(last) @ pose
        angle = rotation_angle_deg(delta)
        return bool(np.linalg.norm(delta[:3, 3]) >= m.merge_min_translation_m or angle >= m.merge_min_rotation_deg)

    def _initial_guess(self, frame: RGBDFrame) -> tuple[np.ndarray, str]:
        if self.use_prior and frame.world_from_camera is not None:
            return np.asarray(frame.world_from_camera, dtype=np.float64), "prior"
        if self.last_pose is None:
            return np.eye(4), "origin"
        return self.last_pose @ self.last_delta, "motion"

    def _remember(self, pose: np.ndarray, in_world: Cloud) -> None:
        if self.last_pose is not None:
            self.last_delta = np.linalg.inv(self.last_pose) @ pose
        self.last_pose = pose
        self._previous = in_world
        self.frames_fused += 1
