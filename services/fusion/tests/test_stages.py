"""Pre-processing, voxels, duplicate removal, the model, Poisson meshes and RPE."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from telepick.datasets import load_frame
from telepick.fusion.cloud import Cloud
from telepick.fusion.dedup import new_point_mask
from telepick.fusion.mesh import is_watertight, poisson_mesh, poisson_mesh_apart
from telepick.fusion.metrics import rpe_from_trajectories
from telepick.fusion.model import Model
from telepick.fusion.preprocess import pass_through, points_from_rgbd, radius_outlier_removal
from telepick.fusion.register import se3_exp
from telepick.fusion.voxelize import voxel_down_sample, voxel_keys
from telepick.messages import CameraIntrinsics, RGBDFrame


def frame(depth: np.ndarray, *, scale: float = 1000.0) -> RGBDFrame:
    h, w = depth.shape
    return RGBDFrame(
        stamp_nanos=1,
        sequence=0,
        colour=np.full((h, w, 3), 100, np.uint8),
        depth=depth.astype(np.uint16),
        depth_scale=scale,
        intrinsics=CameraIntrinsics(width=w, height=h, fx=100.0, fy=100.0, cx=w / 2, cy=h / 2),
    )


def test_back_projection_follows_the_pinhole_model() -> None:
    depth = np.zeros((40, 60), np.uint16)
    depth[10, 50] = 2000  # 2 m at u = 50, v = 10
    depth[0, 0] = 9000  # beyond the range
    cloud = points_from_rgbd(frame(depth), depth_min_m=0.1, depth_max_m=3.0)
    np.testing.assert_allclose(cloud.points, [[(50 - 30) * 2.0 / 100, (10 - 20) * 2.0 / 100, 2.0]])


def test_pass_through_and_radius_outliers() -> None:
    rng = np.random.default_rng(0)
    dense = rng.uniform(0, 0.1, size=(500, 3))
    lonely = np.array([[1.0, 1.0, 1.0]])
    cloud = Cloud(np.vstack([dense, lonely]))
    kept = radius_outlier_removal(cloud, radius_m=0.05, min_neighbours=5)
    assert len(kept) == 500 and not np.any(np.all(kept.points == lonely, axis=1))
    boxed = pass_through(cloud, np.zeros(3), np.full(3, 0.05))
    assert len(boxed) > 0 and np.all(boxed.points <= 0.05)


def test_voxel_down_sampling_averages_each_voxel() -> None:
    points = np.array([[0.001, 0.001, 0.001], [0.003, 0.003, 0.003], [0.5, 0.5, 0.5]])
    colours = np.array([[0, 0, 0], [200, 100, 50], [10, 10, 10]], np.uint8)
    down = voxel_down_sample(Cloud(points, colours), 0.01)
    assert len(down) == 2
    np.testing.assert_allclose(down.points[0], [0.002] * 3)
    np.testing.assert_array_equal(down.colours[0], [100, 50, 25])


def min_spacing(points: np.ndarray) -> float:
    distance, _ = cKDTree(points).query(points, k=2)
    return float(distance[:, 1].min())


def test_duplicate_removal_keeps_points_a_radius_apart_across_frames(kitchen) -> None:
    """Three real frames at their true poses merged: no two model points closer than the radius."""
    radius = 0.01
    model = Model(dedup_radius_m=radius, max_points=10_000_000)
    for index in (0, 5, 10):
        raw = points_from_rgbd(load_frame(kitchen, index), depth_min_m=0.1, depth_max_m=3.0)
        # Deliberately finer than the radius so that duplicates inside one frame exist too.
        cloud = voxel_down_sample(raw, radius / 2)
        pose = kitchen.groundtruth[kitchen.frames[index].timestamp]
        before = len(model)
        added = model.merge(cloud.transformed(pose))
        assert 0 < added < len(cloud) and len(model) == before + added
    assert min_spacing(model.points) >= radius


def test_duplicate_removal_on_random_points() -> None:
    rng = np.random.default_rng(3)
    model = rng.uniform(0, 0.3, size=(2000, 3))
    model = model[new_point_mask(model, np.empty((0, 3)), radius_m=0.02)]
    assert min_spacing(model) >= 0.02
    new = rng.uniform(0, 0.3, size=(2000, 3))
    keep = new_point_mask(new, model, radius_m=0.02)
    merged = np.vstack([model, new[keep]])
    assert min_spacing(merged) >= 0.02
    assert keep.sum() < len(new)


def test_the_model_stays_bounded() -> None:
    rng = np.random.default_rng(4)
    model = Model(dedup_radius_m=0.001, max_points=2000)
    for _ in range(5):
        model.merge(Cloud(rng.uniform(0, 1, size=(1500, 3)), np.zeros((1500, 3), np.uint8)))
    assert len(model) <= 2000 and model.spacing_m > 0.001


def sphere(n: int = 4000, radius: float = 0.1) -> Cloud:
    rng = np.random.default_rng(5)
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return Cloud(directions * radius, np.full((n, 3), 150, np.uint8), directions)


def test_poisson_is_watertight_where_the_input_is() -> None:
    mesh = poisson_mesh(sphere(), depth=6, density_quantile=0.0)
    assert is_watertight(mesh) and len(mesh.triangles) > 100
    o3d_mesh = mesh.to_open3d()
    assert o3d_mesh.is_edge_manifold(allow_boundary_edges=False) and o3d_mesh.is_vertex_manifold()
    radii = np.linalg.norm(mesh.vertices, axis=1)
    assert abs(np.median(radii) - 0.1) < 0.005


def test_poisson_trimming_removes_the_invented_surface() -> None:
    """A half sphere: Poisson closes it, trimming the low-density part opens it again."""
    half = sphere()
    half = half.select(half.points[:, 2] > 0)
    closed = poisson_mesh(half, depth=6, density_quantile=0.0)
    trimmed = poisson_mesh(half, depth=6, density_quantile=0.2)
    assert len(trimmed.vertices) < len(closed.vertices)
    assert not is_watertight(trimmed)
    with pytest.raises(ValueError):
        poisson_mesh(Cloud(half.points), depth=6)


def test_poisson_in_a_child_process_is_the_same_mesh() -> None:
    here = poisson_mesh(sphere(), depth=6, density_quantile=0.1)
    apart = poisson_mesh_apart(sphere(), depth=6, density_quantile=0.1)
    # (Open3D's threads may order ties differently: the same surface, not the same triangle list.)
    assert len(here.triangles) > 100 and abs(len(apart.triangles) - len(here.triangles)) < 0.01 * len(here.triangles)
    assert cKDTree(here.vertices).query(apart.vertices)[0].max() < 1e-3
    with pytest.raises(ValueError, match="needs normals"):  # the child's error reaches the caller
        poisson_mesh_apart(Cloud(sphere().points), depth=6)


def test_rpe_is_zero_for_the_truth_and_sees_a_step() -> None:
    poses = np.array([se3_exp(np.array([0, 0, 0.01 * i, 0.1 * i, 0, 0])) for i in range(5)])
    assert rpe_from_trajectories(poses, poses).translation_rmse_m == pytest.approx(0.0, abs=1e-12)
    shifted = poses.copy()
    shifted[3:, 0, 3] += 0.02  # one relative motion off by 2 cm
    rpe = rpe_from_trajectories(poses, shifted)
    assert rpe.pairs == 4 and rpe.translation_rmse_m == pytest.approx(0.01, rel=1e-6)


def test_a_still_camera_does_not_grow_the_model(kitchen) -> None:
    """Noisy copies of one view are registered but not merged; the camera moving merges again."""
    from telepick.fusion.config import FusionSettings
    from telepick.fusion.fusion import Fusion

    fusion = Fusion(FusionSettings(model={"dedup_radius_m": 0.002}))
    still = load_frame(kitchen, 0)
    pose = kitchen.groundtruth[kitchen.frames[0].timestamp]
    rng = np.random.default_rng(6)
    stats = []
    for sequence in range(4):
        noise = rng.integers(-3, 4, still.depth.shape) * (still.depth > 0)  # +-3 mm of depth noise
        depth = (still.depth.astype(np.int32) + noise).astype(np.uint16)
        frame = still.model_copy(update={"sequence": sequence, "depth": depth, "world_from_camera": pose})
        stats.append(fusion.register_frame(frame))
    assert all(s.ok for s in stats), [s.reason for s in stats]
    assert [s.path.endswith(">still") for s in stats] == [False, True, True, True]
    assert stats[-1].model_points == stats[0].model_points
    moved = load_frame(kitchen, 10)
    moved_stats = fusion.register_frame(
        moved.model_copy(update={"sequence": 9, "world_from_camera": kitchen.groundtruth[kitchen.frames[10].timestamp]})
    )
    assert moved_stats.ok and not moved_stats.path.endswith(">still")
    assert moved_stats.model_points > stats[-1].model_points


def test_voxel_runs_give_the_same_voxels_as_a_plain_sort() -> None:
    """Summing runs of consecutive points first must not change any voxel's mean."""
    rng = np.random.default_rng(8)
    rows = np.repeat(np.arange(200), 150) * 0.002
    cols = np.tile(np.arange(150), 200) * 0.002
    points = np.column_stack([cols, rows, 0.5 + rng.normal(0, 1e-3, rows.size)])  # image order: long runs
    colours = rng.integers(0, 256, (len(points), 3)).astype(np.uint8)
    for cloud in (Cloud(points, colours), Cloud(points[rng.permutation(len(points))], None)):
        down = voxel_down_sample(cloud, 0.01)
        _, inverse, counts = np.unique(voxel_keys(cloud.points, 0.01), return_inverse=True, return_counts=True)
        expected = np.stack([np.bincount(inverse, cloud.points[:, a]) / counts for a in range(3)], axis=1)
        np.testing.assert_allclose(down.points, expected, atol=1e-12)  # both in sorted-key order
        if cloud.colours is not None:
            mean = np.stack([np.bincount(inverse, cloud.colours[:, a].astype(float)) / counts for a in range(3)], 1)
            np.testing.assert_array_equal(down.colours, np.clip(np.rint(mean), 0, 255).astype(np.uint8))


def test_thinning_keeps_about_the_limit_the_same_way_each_time() -> None:
    from telepick.fusion.register import thinned

    rng = np.random.default_rng(9)
    cloud = Cloud(rng.normal(size=(100000, 3)), rng.integers(0, 256, (100000, 3)).astype(np.uint8))
    assert thinned(cloud, None) is cloud and thinned(cloud, 200000) is cloud
    a, b = thinned(cloud, 30000), thinned(cloud, 30000)
    assert abs(len(a) - 30000) < 600
    np.testing.assert_array_equal(a.points, b.points)
    # Each kept point keeps its own colour (rows picked together).
    row = {tuple(p): tuple(c) for p, c in zip(cloud.points[:2000], cloud.colours[:2000], strict=True)}
    assert all(row[tuple(p)] == tuple(c) for p, c in zip(a.points, a.colours, strict=True) if tuple(p) in row)


def test_registration_against_the_model_runs_no_finer_than_its_spacing() -> None:
    from telepick.fusion.config import FusionSettings
    from telepick.fusion.fusion import Fusion

    settings = FusionSettings()
    assert min(settings.registration.voxel_sizes_m) < settings.model.min_voxel_m
    model_scales = [s.voxel_m for s in Fusion(settings).registration.scales]
    assert min(model_scales) == pytest.approx(settings.model.min_voxel_m)
    assert model_scales[:-1] == settings.registration.voxel_sizes_m[:-1]  # the coarse ones as set
    frame_target = FusionSettings(model={"target": "frame"})
    frame_scales = [s.voxel_m for s in Fusion(frame_target).registration.scales]
    assert frame_scales == frame_target.registration.voxel_sizes_m


def test_the_model_target_fits_its_own_normals(livingroom) -> None:
    """The prepared target of the model does not read the model's stored normals (one frame's
    narrow fit each): corrupting them changes nothing, unless target_model_normals asks for them."""
    from telepick.fusion.config import FusionSettings
    from telepick.fusion.fusion import Fusion

    frame = load_frame(livingroom, 0)
    finest = []
    for keep in (False, True):
        fusion = Fusion(FusionSettings(model={"target_model_normals": keep}), use_prior=False)
        assert fusion.register_frame(frame).ok
        before = fusion._targets(fusion.registration, np.eye(4), frame)[-1].normals.copy()
        fusion.model._normals[: len(fusion.model)] = np.random.default_rng(3).normal(size=(len(fusion.model), 3))
        fusion._prepared = None
        after = fusion._targets(fusion.registration, np.eye(4), frame)[-1].normals
        finest.append(np.array_equal(before, after))
    assert finest == [True, False]


def test_frame_to_model_on_the_living_room_is_sub_millimetre_per_frame(livingroom) -> None:
    """Frames 0-4 (the ground truth there is) registered to the model built so far, no prior.
    With the model's own normals the target bent each frame's fit by 0.3-1 mm (0.70 mm RPE);
    with normals fitted on the model crop 0.17 mm (Open3D's coloured ICP: 0.31 mm)."""
    from telepick.fusion.config import FusionSettings
    from telepick.fusion.fusion import Fusion

    def rpe(settings: FusionSettings) -> tuple[float, float]:
        fusion = Fusion(settings, use_prior=False)
        poses, truth = [], []
        for index in range(5):
            stats = fusion.register_frame(load_frame(livingroom, index))
            assert stats.ok, stats.reason
            poses.append(np.asarray(stats.world_from_camera))
            truth.append(livingroom.groundtruth[livingroom.frames[index].timestamp])
        error = rpe_from_trajectories(np.array(truth), np.array(poses))
        return error.translation_rmse_m, error.rotation_rmse_deg

    translation, rotation = rpe(FusionSettings())
    assert translation < 0.0003 and rotation < 0.01, (translation, rotation)
    translation_own, _ = rpe(FusionSettings(model={"target_model_normals": True}))
    assert translation_own > 1.5 * translation, (translation_own, translation)
