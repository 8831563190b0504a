"""Open3D's ICP variants, the references our registration is benchmarked against.

Each takes the same inputs as ours (two clouds and an initial guess) and follows Open3D's own
multi-scale recipe (its colored point cloud registration tutorial): voxel radii 4, 2, 1 cm with
50, 30, 14 iterations, normals from a hybrid search of radius 2 x voxel and 30 neighbours,
correspondences within one voxel radius, relative fitness and RMSE 1e-6. Point-to-point and
point-to-plane use the same schedule so the comparison isolates the objective.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .cloud import Cloud

__all__ = ["METHODS", "Open3DICP", "Open3DRegistration", "to_open3d"]

METHODS = ("o3d-point-to-point", "o3d-point-to-plane", "o3d-colored")


def to_open3d(cloud: Cloud):  # -> open3d.geometry.PointCloud
    """An Open3D point cloud with the same points, colours (0..1) and normals."""
    import open3d as o3d

    out = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(cloud.points)))
    if cloud.colours is not None:
        out.colors = o3d.utility.Vector3dVector(cloud.colours.astype(np.float64) / 255.0)
    if cloud.normals is not None:
        out.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(cloud.normals))
    return out


@dataclass(frozen=True, slots=True)
class Open3DResult:
    target_from_source: np.ndarray
    fitness: float
    inlier_rmse_m: float
    failed: bool  # Open3D raised (e.g. "no correspondences" after the pose flew away)


class Open3DICP:
    """One of Open3D's ICP methods with the multi-scale recipe."""

    def __init__(
        self,
        method: str,
        *,
        voxel_sizes_m: Sequence[float] = (0.04, 0.02, 0.01),
        max_iterations: Sequence[int] = (50, 30, 14),
    ) -> None:
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
        self.method = method
        self.schedule = list(zip(voxel_sizes_m, max_iterations, strict=True))

    def register(self, source, target, initial: np.ndarray | None = None) -> Open3DResult:
        """Register Open3D clouds (see :func:`to_open3d`); never raises on a failed fit."""
        import open3d as o3d

        reg = o3d.pipelines.registration
        estimation: Callable[[], object] = {
            "o3d-point-to-point": reg.TransformationEstimationPointToPoint,
            "o3d-point-to-plane": reg.TransformationEstimationPointToPlane,
            "o3d-colored": reg.TransformationEstimationForColoredICP,
        }[self.method]
        pose = np.eye(4) if initial is None else np.asarray(initial, dtype=np.float64)
        fitness = rmse = 0.0
        failed = False
        for voxel, iterations in self.schedule:
            src = source.voxel_down_sample(voxel)
            tgt = target.voxel_down_sample(voxel)
            if self.method != "o3d-point-to-point":
                search = o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30)
                tgt.estimate_normals(search)
                if self.method == "o3d-colored":
                    src.estimate_normals(search)
            criteria = reg.ICPConvergenceCriteria(
                relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=iterations
            )
            try:
                if self.method == "o3d-colored":
                    result = reg.registration_colored_icp(src, tgt, voxel, pose, estimation(), criteria)
                else:
                    result = reg.registration_icp(src, tgt, voxel, pose, estimation(), criteria)
            except RuntimeError:
                failed = True
                break
            pose, fitness, rmse = np.asarray(result.transformation), result.fitness, result.inlier_rmse
        return Open3DResult(pose.copy(), float(fitness), float(rmse), failed)


class Open3DRegistration:
    """An Open3D method behind the same ``register(source, target, initial)`` as ours."""

    def __init__(self, method: str) -> None:
        self.method = method
        self._icp = Open3DICP(method)

    def register(self, source: Cloud, target: Cloud, initial: np.ndarray | None = None):
        from .register import RegistrationResult

        result = self._icp.register(to_open3d(source), to_open3d(target), initial)
        return RegistrationResult(
            result.target_from_source,
            result.fitness,
            result.inlier_rmse_m,
            0,
            float("nan"),
            self.method + (":failed" if result.failed else ""),
            not result.failed,
        )
