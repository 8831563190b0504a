"""The sensor position of a single view, estimated from the scene alone (viewpoint.py)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from telepick.detector.surface import downsample
from telepick.detector.viewpoint import (
    bare_viewpoint,
    fit_lattice,
    lattice_viewpoint,
    lp_viewpoint,
    refine_viewpoint,
    single_viewpoint,
)


def _ray_cast_view(
    ray_cast: Callable, eye: np.ndarray, rng: np.random.Generator, *, voxel_m: float = 0.004
) -> tuple[np.ndarray, np.ndarray]:
    """A table with boxes on it seen by a pinhole sensor at ``eye``, points in the world frame,
    exact face normals towards the sensor (flat faces: the LP alone lands near the objects),
    down-sampled to ``voxel_m`` (0: the depth image's points as they are)."""
    o3d = pytest.importorskip("open3d")
    scene = o3d.t.geometry.RaycastingScene()
    table = o3d.geometry.TriangleMesh.create_box(0.6, 0.6, 0.01)
    table.translate([-0.3, -0.3, -0.01])
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(table))
    for x, y, size, yaw in [(-0.1, -0.08, 0.06, 0.3), (0.09, 0.05, 0.05, -0.7), (0.0, 0.12, 0.07, 1.1), (0.12, -0.1, 0.04, 0.0)]:
        box = o3d.geometry.TriangleMesh.create_box(size, size * 0.8, size * 0.9)
        box.translate([-size / 2, -size * 0.4, 0.0])
        box.rotate(o3d.geometry.get_rotation_matrix_from_xyz([0.0, 0.0, yaw]), center=[0.0, 0.0, 0.0])
        box.translate([x, y, 0.0])
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))
    points, normals = ray_cast(scene, eye, size=(320, 240), noise=lambda t: rng.normal(0, 0.001, len(t)))
    if not voxel_m:
        return points, normals
    cloud = downsample(points, voxel_m, normals=normals)
    return cloud.points, cloud.normals


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def test_camera_frame_cloud_is_seen_from_the_origin() -> None:
    rng = np.random.default_rng(3)
    # A tilted plane and a box's two faces at 0.5-0.9 m depth, normals towards the origin.
    u, v = rng.uniform(-0.2, 0.2, (2, 3000))
    plane = np.c_[u, v, 0.7 + 0.4 * v]
    normal = np.array([0.0, 0.4, -1.0]) / np.linalg.norm([0.0, 0.4, -1.0])
    face = np.c_[rng.uniform(-0.05, 0.05, 500), rng.uniform(-0.05, 0.05, 500), np.full(500, 0.55)]
    points = np.r_[plane, face]
    normals = np.r_[np.tile(normal, (3000, 1)), np.tile([0.0, 0.0, -1.0], (500, 1))]
    normals += rng.normal(0, 0.02, normals.shape)  # slightly noisy estimates
    assert np.allclose(single_viewpoint(points, normals, 4000), 0.0)
    # The same cloud moved into a world frame (origin amid the points) is no camera frame.
    moved = points - points.mean(axis=0)
    estimate = single_viewpoint(moved, normals, 4000)
    assert estimate is None or np.linalg.norm(estimate) > 0.05


def test_world_frame_view_is_refined_towards_the_sensor(ray_cast: Callable) -> None:
    rng = np.random.default_rng(0)
    az, el = 2.5, np.radians(50)
    eye = 0.75 * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    points, normals = _ray_cast_view(ray_cast, eye, rng)
    centre = points.mean(axis=0)
    tip = lp_viewpoint(points, normals / np.linalg.norm(normals, axis=1)[:, None])
    estimate = single_viewpoint(points, normals, 4000)
    assert tip is not None and estimate is not None
    # The tip alone sits near the objects; the refined one near the sensor's direction and range.
    assert _angle_deg(estimate - centre, eye - centre) < 12.0
    assert np.linalg.norm(estimate - eye) < 0.3
    assert np.linalg.norm(estimate - eye) < np.linalg.norm(tip - eye) - 0.1


def _scrambled(normals: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The normals' lines only: each sign at random (a file of bare points, normals estimated)."""
    lines = normals / np.linalg.norm(normals, axis=1)[:, None]
    return lines * rng.choice([-1.0, 1.0], len(lines))[:, None]


def test_bare_points_are_seen_from_near_the_sensor(ray_cast: Callable) -> None:
    rng = np.random.default_rng(1)
    az, el = -1.0, np.radians(45)
    eye = 0.75 * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    points, normals = _ray_cast_view(ray_cast, eye, rng)
    lines = _scrambled(normals, rng)
    centre = points.mean(axis=0)
    estimate = bare_viewpoint(points, lines, up=np.array([0.0, 0.0, 1.0]))
    assert estimate is not None
    assert _angle_deg(estimate - centre, eye - centre) < 12.0
    assert np.linalg.norm(estimate - eye) < 0.3
    # The same points in the sensor's frame: the origin.
    z = (centre - eye) / np.linalg.norm(centre - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    sensor_from_world = np.stack([x, np.cross(z, x), z])
    in_sensor = (points - eye) @ sensor_from_world.T
    assert np.allclose(bare_viewpoint(in_sensor, lines @ sensor_from_world.T), 0.0)


def test_bare_fused_scan_has_no_one_sensor(ray_cast: Callable) -> None:
    """Views from four sides merged: no position sees them as one depth layer."""
    rng = np.random.default_rng(2)
    views = []
    for az in (0.3, 0.3 + np.pi / 2, 0.3 + np.pi, 0.3 + 1.5 * np.pi):
        eye = 0.75 * np.array([np.cos(az) * np.cos(0.8), np.sin(az) * np.cos(0.8), np.sin(0.8)])
        views.append(_ray_cast_view(ray_cast, eye, rng))
    fused = downsample(np.concatenate([v[0] for v in views]), 0.004, normals=np.concatenate([v[1] for v in views]))
    assert bare_viewpoint(fused.points, _scrambled(fused.normals, rng), up=np.array([0.0, 0.0, 1.0])) is None


def test_bare_fused_scan_is_not_seen_from_under_the_table() -> None:
    """The twin's fused scan of five made-up parts as bare points, in the world frame: its origin
    lies on the floor, 0.4 m under the table, outside the points' bounds. From there a few
    conflicts passed it for a sensor frame's origin, and the normals, turned down towards it,
    lost every part (0 of 5)."""
    from telepick.detector.bench import UNSEEN_SEED
    from telepick.detector.detector import Detector
    from telepick.detector.scenes import make_scene, unseen_parts

    # The bench's second unseen fused scan (bench.unseen_scene("fused", 2, ...)).
    scene = make_scene(seed=2, objects=5, kind="fused", elevation_deg=55.0, meshes=unseen_parts(UNSEEN_SEED + 2))
    prepared = Detector().prepare_scene(scene.points, colours=scene.colours)
    table_z = float(np.median(scene.points[:, 2]))
    assert prepared.viewpoint is None or prepared.viewpoint[2] > table_z + 0.2


def test_a_scene_of_bare_points_is_prepared_as_seen_from_its_sensor(ray_cast: Callable) -> None:
    """No normals in the file: the prepared scene still has its sensor, and normals facing it."""
    from telepick.detector.detector import Detector

    rng = np.random.default_rng(4)
    az, el = 0.7, np.radians(50)
    eye = 0.75 * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    points, _ = _ray_cast_view(ray_cast, eye, rng)
    scene = Detector().prepare_scene(points)
    assert scene.oriented and scene.viewpoint is not None
    # The direction is what visibility needs most; the range is the loose part of the estimate.
    centre = points.mean(axis=0)
    assert _angle_deg(scene.viewpoint - centre, eye - centre) < 12.0
    assert 0.5 < np.linalg.norm(scene.viewpoint - centre) / np.linalg.norm(eye - centre) < 2.0
    facing = np.einsum("ij,ij->i", scene.normals, scene.viewpoint - scene.points)
    assert np.mean(facing > 0) > 0.97
    # Searched, so only good to degrees: no fit along its rays (Detector._fit_along_rays).
    assert scene.viewpoint_searched
    assert not Detector().prepare_scene(points, viewpoint=eye).viewpoint_searched
    assert not Detector().prepare_scene(points - eye).viewpoint_searched  # in the sensor's frame: the origin


def _eye(az: float, el_deg: float, range_m: float = 0.75) -> np.ndarray:
    el = np.radians(el_deg)
    return range_m * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])


def test_a_depth_image_is_seen_from_its_sensor_exactly(ray_cast: Callable) -> None:
    """A depth image's points lie on its pixels' rays, whatever their noise along them: from a
    start 15 degrees and 15 cm off, the pinhole fit lands on the sensor."""
    rng = np.random.default_rng(5)
    eye = _eye(-2.0, 55)
    points, _ = _ray_cast_view(ray_cast, eye, rng, voxel_m=0.0)
    start = _eye(-2.0 + np.radians(15), 50, 0.9)
    found = lattice_viewpoint(points, start)
    assert found is not None
    assert np.linalg.norm(found - eye) < 1e-3
    # Down-sampled coarser than a pixel's footprint (2.6 mm at 0.75 m): voxels average
    # neighbouring pixels off their rays, and the fit comes out centimetres off: not one image.
    for voxel_m in (0.004, 0.006):
        assert lattice_viewpoint(downsample(points, voxel_m).points, start) is None


def test_points_on_no_pixel_grid_have_no_lattice_viewpoint(ray_cast: Callable) -> None:
    rng = np.random.default_rng(6)
    eye = _eye(0.5, 50)
    points, _ = _ray_cast_view(ray_cast, eye, rng, voxel_m=0.0)
    fitted = fit_lattice(points, eye)
    assert fitted is not None and fitted.coherence > 0.9  # from the sensor itself: whole pixels apart
    # Moved 1 mm sideways at random (a sampled surface, a filtered cloud): chance.
    assert lattice_viewpoint(points + rng.normal(0, 0.001, points.shape), eye) is None
    # Two views merged: no one pinhole, seen from either.
    other = _eye(0.5 + np.pi / 2, 50)
    merged = np.r_[points, _ray_cast_view(ray_cast, other, rng, voxel_m=0.0)[0]]
    assert lattice_viewpoint(merged, eye) is None and lattice_viewpoint(merged, other) is None
    # Bad starts and inputs: None, no error.
    assert lattice_viewpoint(points, np.full(3, np.nan)) is None
    assert lattice_viewpoint(points[:10], eye) is None
    assert lattice_viewpoint(points, points.mean(axis=0)) is None


def test_a_scene_of_a_depth_images_bare_points_is_fitted_along_its_rays(ray_cast: Callable) -> None:
    """Bare points of a depth image (no normals, world frame): the searched sensor is made
    exact on the pixel grid, so the scene is fitted along its rays (not viewpoint_searched)."""
    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector

    rng = np.random.default_rng(7)
    eye = _eye(2.2, 48)
    points, _ = _ray_cast_view(ray_cast, eye, rng, voxel_m=0.0)
    scene = Detector().prepare_scene(points)
    assert scene.viewpoint is not None and np.linalg.norm(scene.viewpoint - eye) < 1e-3
    assert not scene.viewpoint_searched
    # Without the pinhole fit: the search's estimate, degrees off.
    searched = Detector(DetectionConfig(viewpoint_lattice=False)).prepare_scene(points)
    assert searched.viewpoint_searched and np.linalg.norm(searched.viewpoint - eye) > 5e-3


def test_a_depth_image_is_seen_from_its_sensor_from_a_start_half_a_metre_off() -> None:
    """The bench's tenth view of made-up parts (bench.unseen_scene("view", 9, ...)) as bare
    points: the search puts its sensor 46 cm off. Fitted on all the pairs from there, the pinhole
    ran off (400 evaluations, no grid); on a fifth of them first it lands on the sensor."""
    from telepick.detector.bench import UNSEEN_SEED, bench_scene
    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector
    from telepick.detector.scenes import unseen_parts

    scene = bench_scene("view", 9, meshes=unseen_parts(UNSEEN_SEED + 9))
    eye = scene.cameras[0][:3, 3]
    searched = Detector(DetectionConfig(viewpoint_lattice=False)).prepare_scene(scene.points, colours=scene.colours)
    assert np.linalg.norm(searched.viewpoint - eye) > 0.3
    prepared = Detector().prepare_scene(scene.points, colours=scene.colours)
    assert not prepared.viewpoint_searched and np.linalg.norm(prepared.viewpoint - eye) < 1e-3


def test_the_viewpoint_search_on_two_threads_finds_what_it_finds_on_one(ray_cast: Callable) -> None:
    """The search scores its positions on ``workers`` threads: each position's conflicts are its
    own, so the sensor found is the same to the bit."""
    rng = np.random.default_rng(9)
    eye = _eye(-0.7, 45)
    points, normals = _ray_cast_view(ray_cast, eye, rng)
    lines = normals * rng.choice([-1.0, 1.0], len(normals))[:, None]
    up = np.array([0.0, 0.0, 1.0])
    one = bare_viewpoint(points, lines, up=up, workers=1)
    assert one is not None and _angle_deg(one - points.mean(axis=0), eye - points.mean(axis=0)) < 10
    assert np.array_equal(bare_viewpoint(points, lines, up=up, workers=2), one)
    start = lp_viewpoint(points[::4], normals[::4])
    assert start is not None

    refined = refine_viewpoint(points, normals, start, workers=1)
    assert not np.array_equal(refined, start)  # searched, not kept as it started
    assert np.array_equal(refine_viewpoint(points, normals, start, workers=2), refined)
