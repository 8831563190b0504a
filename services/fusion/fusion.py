"""Fusion: every frame filtered, registered and merged into one model, in one readable method.

``Fusion.register_frame`` runs the paper's pipeline step by step; the stages are the plain
modules next to this one (``preprocess``, ``voxelize``, ``normals``, ``register``, ``coarse``,
``dedup``/``model``, ``mesh``) built from the settings by the ``get_*`` factories below.
"""

from __future__ import annotations

import time
from typing import Protocol

import numpy as np
from scipy.spatial import cKDTree

from telepick.messages import FrameStats, RGBDFrame

from .cloud import Cloud
from .coarse import fpfh_ransac
from .config import FusionSettings, RegistrationConfig
from .mesh import TriangleMesh, poisson_mesh
from .model import Model
from .normals import estimate_normals, neighbours
from .preprocess import (
    FrameError,
    check_frame,
    pass_through,
    points_from_rgbd,
    radius_outlier_removal,
)
from .register import RegistrationResult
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


class Fusion:
    """Registers RGB-D frames into a bounded model of the cell (no bus: the service wraps it)."""

    def __init__(self, settings: FusionSettings, *, method: str = "telepick", use_prior: bool | None = None) -> None:
        self.settings = settings
        self.method = method
        self.use_prior = settings.stream.use_prior if use_prior is None else use_prior
        self.registration = get_registration(method, settings.registration)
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

    def mesh(self) -> TriangleMesh:
        """Screened Poisson mesh of the model as it is now."""
        m = self.settings.mesh
        return poisson_mesh(self.model.cloud(), depth=m.depth, density_quantile=m.density_quantile, scale=m.scale)

    # Private interface ----------------------------------------------------------------------
    def _register(self, frame: RGBDFrame, start: float) -> FrameStats:
        pre = self.settings.preprocess
        # Refuse frames that cannot be fused (empty, wrong size, no depth, bad prior).
        expected = (pre.expected_width, pre.expected_height) if pre.expected_width and pre.expected_height else None
        check_frame(frame, expected_size=expected)
        # Back-project the valid depth inside the depth range.
        raw = points_from_rgbd(
            frame, depth_min_m=pre.depth_min_m, depth_max_m=pre.depth_max_m, pixel_stride=pre.pixel_stride
        )
        if len(raw) < MIN_POINTS:
            raise FrameError(f"too few valid depth points ({len(raw)}) in [{pre.depth_min_m}, {pre.depth_max_m}] m")
        # Down-sample to the model spacing, remove flying pixels, estimate normals (for merging).
        merge_cloud = self._merge_cloud(raw)
        if len(merge_cloud) < MIN_POINTS:
            raise FrameError(f"too few points ({len(merge_cloud)}) left after outlier removal")
        # Initial guess: the frame's prior, else constant velocity from the last two poses.
        guess, path = self._initial_guess(frame)
        result: RegistrationResult | None = None
        if len(self.model) == 0:
            # First frame: it defines the model (at its prior, or at the origin).
            pose, path = guess, f"{path}:first"
        else:
            # Target: what the model shows a camera at the guess (or the previous frame).
            target = self._target(guess, frame)
            if len(target) < MIN_POINTS:
                raise FrameError(f"the model has only {len(target)} points in view of the initial pose")
            # Fine alignment from the guess.
            result = self.registration.register(raw, target, guess)
            path = f"{path}>{result.path}"
            # A poor fit is retried from a global alignment (FPFH + RANSAC); the better one is kept.
            if result.fitness < self.settings.coarse.min_fitness:
                result, path = self._retry_from_ransac(raw, target, result, path)
            pose = result.target_from_source
        if not np.isfinite(pose).all():
            raise FrameError("registration gave a non-finite pose")
        # Into the world, inside the workspace box, duplicate-free into the model.
        in_world = merge_cloud.transformed(pose)
        if self._box is not None:
            in_world = pass_through(in_world, *self._box)
        added = self.model.merge(in_world)
        self._remember(pose, in_world)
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

    def _merge_cloud(self, raw: Cloud) -> Cloud:
        pre = self.settings.preprocess
        cfg = self.settings.registration
        down = voxel_down_sample(raw, self.model.spacing_m)
        down = radius_outlier_removal(down, radius_m=pre.outlier_radius_m, min_neighbours=pre.outlier_min_neighbours)
        if len(down) < 3:
            return down
        index = neighbours(cKDTree(down.points), down.points, k=cfg.knn, radius_m=cfg.normal_radius_factor * self.model.spacing_m)
        normals = estimate_normals(down.points, index, viewpoint=np.zeros(3))
        return Cloud(down.points, down.colours, normals, np.zeros(3))

    def _initial_guess(self, frame: RGBDFrame) -> tuple[np.ndarray, str]:
        if self.use_prior and frame.world_from_camera is not None:
            return np.asarray(frame.world_from_camera, dtype=np.float64), "prior"
        if self.last_pose is None:
            return np.eye(4), "origin"
        return self.last_pose @ self.last_delta, "motion"

    def _target(self, guess: np.ndarray, frame: RGBDFrame) -> Cloud:
        if self.settings.model.target == "frame" and self._previous is not None:
            return self._previous
        pre = self.settings.preprocess
        return self.model.visible(
            guess,
            frame.intrinsics,
            depth_min_m=pre.depth_min_m,
            depth_max_m=pre.depth_max_m,
            margin_m=self.settings.model.target_margin_m,
        )

    def _retry_from_ransac(
        self, raw: Cloud, target: Cloud, result: RegistrationResult, path: str
    ) -> tuple[RegistrationResult, str]:
        c = self.settings.coarse
        coarse = fpfh_ransac(
            raw, target, voxel_m=c.voxel_m, distance_factor=c.distance_factor,
            max_iterations=c.max_iterations, confidence=c.confidence,
        )
        refined = self.registration.register(raw, target, coarse.target_from_source)
        if refined.fitness > result.fitness:
            return refined, f"{path}>ransac>{refined.path}"
        return result, f"{path}>ransac:rejected"

    def _remember(self, pose: np.ndarray, in_world: Cloud) -> None:
        if self.last_pose is not None:
            self.last_delta = np.linalg.inv(self.last_pose) @ pose
        self.last_pose = pose
        self._previous = in_world
        self.frames_fused += 1
