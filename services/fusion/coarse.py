"""Global (coarse) alignment without a prior: FPFH features matched by RANSAC (Open3D)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .baselines import to_open3d
from .cloud import Cloud

__all__ = ["CoarseResult", "fpfh_ransac"]


@dataclass(frozen=True, slots=True)
class CoarseResult:
    target_from_source: np.ndarray
    fitness: float
    inlier_rmse_m: float


def fpfh_ransac(
    source: Cloud,
    target: Cloud,
    *,
    voxel_m: float,
    distance_factor: float = 1.5,
    max_iterations: int = 100000,
    confidence: float = 0.999,
    seed: int = 0,
) -> CoarseResult:
    """``target_from_source`` from FPFH correspondences (mutual) and RANSAC on 3-point samples.

    Both clouds are down-sampled to ``voxel_m``; normals use a 2-voxel radius and FPFH a
    5-voxel one. Pairs of matched points must agree in edge length (0.9) and distance.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    distance = distance_factor * voxel_m

    def features(cloud: Cloud):
        down = to_open3d(Cloud(cloud.points, cloud.colours)).voxel_down_sample(voxel_m)
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel_m, max_nn=30))
        fpfh = reg.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel_m, max_nn=100))
        return down, fpfh

    src, src_f = features(source)
    tgt, tgt_f = features(target)
    if len(src.points) < 3 or len(tgt.points) < 3:
        return CoarseResult(np.eye(4), 0.0, 0.0)
    result = reg.registration_ransac_based_on_feature_matching(
        src,
        tgt,
        src_f,
        tgt_f,
        True,
        distance,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [
            reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            reg.CorrespondenceCheckerBasedOnDistance(distance),
        ],
        reg.RANSACConvergenceCriteria(max_iterations, confidence),
    )
    return CoarseResult(np.asarray(result.transformation).copy(), float(result.fitness), float(result.inlier_rmse))
