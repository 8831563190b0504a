"""The fit along the sensor's rays: a part's pose from noisy depth, and in the detector."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from telepick.detector.bench import (
    _shipped_mesh,
    _templates,
    bench_scene,
    symmetric_errors,
    symmetries,
)
from telepick.detector.config import DetectionConfig, part_diameter
from telepick.detector.detector import Detector
from telepick.detector.rayfit import MeshRays, fit_along_rays, ray_cost
from telepick.fusion.register import se3_exp
from telepick.objectdb.files import sample_surface
from telepick.robot.assets import object_catalogue
from telepick.transforms import rotation_angle_deg


def _view_of(mesh: MeshRays, pose: np.ndarray, viewpoint: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """The points a depth sensor at ``viewpoint`` measures on the posed mesh: a grid of rays
    (1 mm apart at the part), each range with Gaussian noise of ``sigma`` along its ray."""
    towards = pose[:3, 3] - viewpoint
    distance = np.linalg.norm(towards)
    forward = towards / distance
    side = np.cross(forward, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    up = np.cross(side, forward)
    grid = np.arange(-0.05, 0.05, 0.001) / distance
    a, b = np.meshgrid(grid, grid)
    directions = forward + a.reshape(-1, 1) * side + b.reshape(-1, 1) * up
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    ranges, _ = mesh.cast(pose[:3, :3].T @ (viewpoint - pose[:3, 3]), directions @ pose[:3, :3])
    hit = np.isfinite(ranges)
    ranges = ranges[hit] + rng.normal(0.0, sigma, hit.sum())
    return viewpoint + directions[hit] * ranges[:, None]


def test_a_part_seen_under_noise_along_the_rays_is_fitted_from_a_start_five_degrees_off() -> None:
    """obj_09 (10 cm) seen from 0.7 m under 3 mm of depth noise, started 5 degrees and 3 mm off:
    the fit lands within a degree and a millimetre; point-to-plane ICP of the same points onto
    the model's surface, from the same start, stays degrees off."""
    import open3d as o3d

    vertices, triangles = _shipped_mesh("tless_obj_09")
    mesh = MeshRays(vertices, triangles)
    rng = np.random.default_rng(3)
    truth = np.eye(4)
    truth[:3, :3] = se3_exp(np.array([0.3, -0.2, 0.9, 0, 0, 0]))[:3, :3]
    truth[:3, 3] = [0.1, 0.05, 0.8]
    viewpoint = np.array([0.5, -0.3, 1.3])
    points = _view_of(mesh, truth, viewpoint, 0.003, rng)
    assert len(points) > 1000
    start = truth.copy()
    start[:3, :3] = se3_exp(np.radians(5.0) * np.array([0.6, 0.0, 0.8, 0, 0, 0]))[:3, :3] @ truth[:3, :3]
    start[:3, 3] += [0.002, -0.002, 0.001]
    fit = fit_along_rays(mesh, points, viewpoint, 0.003, start)
    assert rotation_angle_deg(truth[:3, :3].T @ fit.pose[:3, :3]) < 1.0
    assert np.linalg.norm(fit.pose[:3, 3] - truth[:3, 3]) < 0.001
    assert fit.cost_after < fit.cost_before and fit.rays > 0.9 * len(points)

    reg = o3d.pipelines.registration
    surface, normals = sample_surface(np.asarray(vertices, float), np.asarray(triangles), count=40000, seed=1)[:2]
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(surface))
    target.normals = o3d.utility.Vector3dVector(normals)
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    model_from_scene = np.linalg.inv(start)
    for distance in (0.006, 0.003):
        model_from_scene = reg.registration_icp(
            source, target, distance, model_from_scene, reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(max_iteration=30),
        ).transformation  # fmt: skip
    icp = np.linalg.inv(model_from_scene)
    assert rotation_angle_deg(truth[:3, :3].T @ icp[:3, :3]) > 2 * rotation_angle_deg(truth[:3, :3].T @ fit.pose[:3, :3])


def test_the_ray_cost_is_lowest_at_the_true_pose_and_refuses_a_bad_noise() -> None:
    """The depth image's robust misfit: near 0.3 per ray at the truth under its own noise (Tukey's
    rho of a unit Gaussian at 2.5 sigmas), higher for the part turned half round about its
    axis, 1 for rays that meet nothing; a noise of 0 or NaN is refused."""
    vertices, triangles = _shipped_mesh("tless_obj_09")
    mesh = MeshRays(vertices, triangles)
    truth = np.eye(4)
    truth[:3, 3] = [0.0, 0.0, 0.8]
    viewpoint = np.array([0.3, 0.2, 1.5])
    points = _view_of(mesh, truth, viewpoint, 0.002, np.random.default_rng(1))
    at_truth = ray_cost(mesh, points, viewpoint, 0.002, truth)
    flipped = truth @ np.diag([1.0, -1.0, -1.0, 1.0])
    assert 0.2 < at_truth < 0.4
    assert ray_cost(mesh, points, viewpoint, 0.002, flipped) > at_truth + 0.1
    assert ray_cost(mesh, points + [1.0, 0.0, 0.0], viewpoint + [1.0, 0.0, 0.0], 0.002, np.eye(4)) == 1.0
    for bad in (0.0, float("nan")):
        with pytest.raises(ValueError, match="depth noise"):
            ray_cost(mesh, points, viewpoint, bad, truth)


def test_rays_that_miss_the_part_leave_its_pose_as_it_was() -> None:
    vertices, triangles = _shipped_mesh("tless_obj_09")
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, 0.8]
    far = np.random.default_rng(0).uniform(-0.1, 0.1, (200, 3)) + [1.0, 1.0, 0.0]  # beside it, not on it
    fit = fit_along_rays(MeshRays(vertices, triangles), far, np.zeros(3), 0.003, pose)
    assert np.array_equal(fit.pose, pose) and fit.rays == 0
    none = fit_along_rays(MeshRays(vertices, triangles), np.zeros((0, 3)), np.zeros(3), 0.003, pose)
    assert np.array_equal(none.pose, pose) and none.rays == 0


def test_the_detector_fits_a_single_views_instances_along_its_rays() -> None:
    """The bench's twin view 4: obj_09's refined pose was 4.9 degrees off before the fit along
    the rays (point-to-plane pairing on its cluster); with it, under a degree. Without the mesh
    the template gets no such fit."""
    scene = bench_scene("view", 4)
    names = sorted({o.name for o in scene.objects})
    shipped = _templates(names)
    config = DetectionConfig().for_parts(part_diameter(p) for p, _ in shipped.values())
    detector = Detector(config)
    prepared = detector.prepare_scene(scene.points, colours=scene.colours, normals=scene.normals)
    [part] = [o for o in scene.objects if o.name == "tless_obj_09"]
    vertices, triangles = _shipped_mesh(part.name)
    syms = symmetries(vertices, triangles)

    def rotation_error(mesh: tuple | None) -> float:
        points, normals = shipped[part.name]
        template = detector.prepare_template(part.name, points, normals=normals, mesh=mesh)
        [found] = [f for f in detector.detect(prepared, [template]) if np.linalg.norm(f.scene_from_model[:3, 3] - part.world_from_object[:3, 3]) < 0.02]
        return symmetric_errors(found.scene_from_model, part.world_from_object, vertices, syms)[1]

    assert rotation_error((vertices, triangles)) < 1.0
    assert rotation_error(None) > 3.0


def test_a_near_symmetric_turn_is_told_from_the_part_by_the_rays(mssd_of_found: Callable) -> None:
    """The bench's twin view 3: obj_06 (a near-symmetric T-LESS part) was found turned half
    round by the choice of cluster fits (support, share explained, tightness); fitted along the
    rays, the turn the depth image fits best is the part's."""
    scene = bench_scene("view", 3)
    [part] = [o for o in scene.objects if o.name == "tless_obj_06"]
    shipped = _templates(sorted(object_catalogue()))  # the bench's request: every shipped part
    points, normals = shipped[part.name]
    vertices, triangles = _shipped_mesh(part.name)
    detector = Detector(DetectionConfig().for_parts(part_diameter(p) for p, _ in shipped.values()))
    prepared = detector.prepare_scene(scene.points, colours=scene.colours, normals=scene.normals)
    template = detector.prepare_template(part.name, points, normals=normals, mesh=(vertices, triangles))
    errors = mssd_of_found(detector.detect(prepared, [template]), part.world_from_object, vertices, triangles)
    assert errors and min(errors) < 0.1 * part_diameter(vertices), errors


@pytest.mark.parametrize(("seed", "name"), [(2, "tless_obj_25"), (1, "tless_obj_06")])
def test_a_turn_that_would_hide_what_the_sensor_saw_is_not_chosen(seed: int, name: str, mssd_of_found: Callable) -> None:
    """The bench's twin cluttered views 2 and 1: the part and its half turn fit their cluster's
    rays alike (mean costs 0.4665 and 0.4663; 0.5063 and 0.5019), and the half turn was kept
    (MSSD 0.85 of the diameter). It stands out where the part does not, over table the sensor
    saw: those rays, seen past it, count against it (Detector._seen_through)."""
    scene = bench_scene("cluttered", seed)
    [part] = [o for o in scene.objects if o.name == name]
    shipped = _templates(sorted(object_catalogue()))
    points, normals = shipped[name]
    vertices, triangles = _shipped_mesh(name)
    detector = Detector(DetectionConfig().for_parts(part_diameter(p) for p, _ in shipped.values()))
    prepared = detector.prepare_scene(scene.points, colours=scene.colours, normals=scene.normals)
    template = detector.prepare_template(name, points, normals=normals, mesh=(vertices, triangles))
    errors = mssd_of_found(detector.detect(prepared, [template]), part.world_from_object, vertices, triangles)
    assert errors and min(errors) < 0.1 * part_diameter(vertices), errors
