"""The sim camera: rendered depth lies on the meshes within the stereo noise model."""

from __future__ import annotations

import numpy as np
import pytest

from telepick.capture.config import DepthNoiseSettings, SimCameraSettings
from telepick.capture.render import TwinRenderer, depth_sigma_m, hand_eye, shade, stereo_depth
from telepick.capture.source import SimCamera
from telepick.robot.kinematics import RobotModel
from telepick.robot.scan import scan_waypoints
from telepick.robot.world import CellWorld


@pytest.fixture(scope="module")
def waypoints(model: RobotModel, world: CellWorld) -> np.ndarray:
    return scan_waypoints(model, world_from_base=world.world_from_base, table_height_m=world.layout.table_height_m)


def camera(**noise) -> SimCameraSettings:
    return SimCameraSettings(noise=DepthNoiseSettings(**noise)).scaled(160, 120)


def back_project(depth_m: np.ndarray, cam: SimCameraSettings, world_from_camera: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u]
    points = np.c_[(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z]
    return points @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]


def distance_to_world(world: CellWorld, points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for body in world.bodies:
        scene.add_triangles(body.vertices_in_world().astype(np.float32), body.triangles.astype(np.uint32))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def test_noise_free_depth_lies_exactly_on_the_meshes(model, world, waypoints) -> None:
    cam = camera(disparity_sigma_px=0.0)
    sim = SimCamera(cam, model=model)
    frame, true = sim.frame(world, waypoints[3], stamp_nanos=0)
    depth = frame.depth / frame.depth_scale
    assert (depth > 0).mean() > 0.6
    distance = distance_to_world(world, back_project(depth, cam, true))
    assert np.quantile(distance, 0.999) < 1.0 / frame.depth_scale + 1e-4


def test_depth_error_follows_the_disparity_noise_model(model, world, waypoints) -> None:
    cam = camera()
    renderer = TwinRenderer(cam, model=model)
    _, true_mount = hand_eye(cam.hand_eye)
    rng = np.random.default_rng(0)
    errors, sigmas, depths = [], [], []
    for q in waypoints[::4]:
        pose = world.world_from_base @ model.base_from_tool0(q) @ true_mount
        result = renderer.render(pose, world, arm_q=q)
        measured = stereo_depth(result, cam, rng) / cam.depth_scale
        valid = measured > 0
        ideal = result.depth_m[valid]
        errors.append(measured[valid] - ideal)
        sigmas.append(depth_sigma_m(ideal, fx=cam.fx, noise=cam.noise))
        depths.append(ideal)
        # Back-projected points lie on the meshes within the model (4 sigma + quantisation).
        distance = distance_to_world(world, back_project(measured, cam, pose))
        bound = 4 * depth_sigma_m(measured[valid], fx=cam.fx, noise=cam.noise) + 1.0 / cam.depth_scale
        assert np.mean(distance <= bound) > 0.995
    normalised = np.concatenate(errors) / np.concatenate(sigmas)
    assert abs(np.mean(normalised)) < 0.05  # unbiased
    assert 0.9 < np.std(normalised) < 1.15  # as large as the model says
    # ... which grows with depth squared: far points are noisier than near ones.
    depth = np.concatenate(depths)
    error = np.abs(np.concatenate(errors))
    near, far = error[depth < np.quantile(depth, 0.3)], error[depth > np.quantile(depth, 0.7)]
    assert np.median(far) > 1.5 * np.median(near)


def test_holes_at_grazing_angles_edges_and_beyond_range(model, world) -> None:
    cam = camera(max_depth_m=1.0)
    renderer = TwinRenderer(cam, model=model)
    from telepick.robot.scan import look_at

    # Low over the table, looking along it: grazing table top, objects' edges, far walls.
    pose = look_at(np.array([-0.55, 0.05, 0.47]), np.array([0.4, 0.0, 0.40]))
    result = renderer.render(pose, world)
    depth = stereo_depth(result, cam, np.random.default_rng(1)) / cam.depth_scale
    assert np.all(depth[result.depth_m > 1.25] == 0)  # beyond range (5 sigma of noise past it)
    assert np.all(depth <= 1.0)
    grazing = result.cos_incidence < np.cos(np.deg2rad(85.5))
    assert grazing.any()
    assert np.all(depth[grazing] == 0)
    # Depth edges: pixels next to a large jump in ideal depth carry no depth.
    ideal = result.depth_m
    jump = np.abs(np.diff(ideal, axis=1)) > 0.1 * np.minimum(ideal[:, 1:], ideal[:, :-1])
    edge = np.zeros_like(ideal, dtype=bool)
    edge[:, 1:] |= jump
    edge[:, :-1] |= jump
    assert edge.any()
    assert np.all(depth[edge] == 0)
    # Away from edges (3 % jumps, 3 px, which also covers the stereo-occluded bands) and
    # seen head-on enough, near surfaces keep their depth.
    soft = np.zeros_like(edge)
    soft[:, 1:] |= np.abs(np.diff(ideal, axis=1)) > 0.03 * np.minimum(ideal[:, 1:], ideal[:, :-1])
    soft[1:, :] |= np.abs(np.diff(ideal, axis=0)) > 0.03 * np.minimum(ideal[1:, :], ideal[:-1, :])
    near_edge = soft.copy()
    for dv in range(-3, 4):
        for du in range(-3, 4):
            near_edge |= np.roll(np.roll(soft, dv, axis=0), du, axis=1)
    near_valid = (result.depth_m > 0.15) & (result.depth_m < 0.9) & ~near_edge & (result.cos_incidence > 0.5)
    assert near_valid.sum() > 1000
    assert np.mean(depth[near_valid] > 0) > 0.95


def test_the_scan_keeps_the_arm_out_of_view(model, world) -> None:
    from telepick.robot.scan import HOME_POSITIONS_RAD, scan_trajectory
    from telepick.robot.trajectory import JointSpline

    times, positions, velocities = scan_trajectory(
        model, np.array(HOME_POSITIONS_RAD), world_from_base=world.world_from_base, table_height_m=world.layout.table_height_m
    )
    spline = JointSpline.through(times, positions, velocities)
    renderer = TwinRenderer(camera(), model=model)
    _, true_mount = hand_eye(renderer.camera.hand_eye)
    # Every waypoint and the motion between them (3 samples per segment).
    for q in spline.sample(np.linspace(0.0, times[-1], 3 * len(times)))[0]:
        pose = world.world_from_base @ model.base_from_tool0(q) @ true_mount
        renderer.render(pose, world, arm_q=q)
        assert renderer.last_robot_pixels == 0


def test_shading_is_lambertian_under_the_cell_lights(model, world, waypoints) -> None:
    """The vectorised shading equals the textbook formula, pixel by pixel (noise off)."""
    cam = camera()
    lighting = cam.lighting.model_copy(update={"colour_noise_sigma": 0.0})
    renderer = TwinRenderer(cam, model=model)
    _, true_mount = hand_eye(cam.hand_eye)
    for q in waypoints[[0, 14]]:
        pose = world.world_from_base @ model.base_from_tool0(q) @ true_mount
        result = renderer.render(pose, world, arm_q=q)
        colour = shade(result, lighting, np.random.default_rng(0)).reshape(-1, 3).astype(float)
        hit = np.isfinite(result.depth_m).reshape(-1)
        points = result.points.reshape(-1, 3)[hit].astype(float)
        normals = result.normals.reshape(-1, 3)[hit].astype(float)
        towards = pose[:3, 3] - points
        normals *= np.sign(np.einsum("ij,ij->i", normals, towards))[:, None]  # facing the camera
        irradiance = np.full(len(points), lighting.ambient)
        for light in lighting.lights_m:
            to_light = np.asarray(light) - points
            cos = np.einsum("ij,ij->i", normals, to_light) / np.linalg.norm(to_light, axis=1)
            irradiance += lighting.light_intensity * np.maximum(cos, 0.0)
        linear = np.clip(result.albedo.reshape(-1, 3)[hit] * irradiance[:, None], 0.0, 1.0)
        expected = np.round(255.0 * linear ** (1 / 2.2))
        assert np.abs(colour[hit] - expected).max() <= 1.0
        assert np.all(colour[~hit] == 0)


def test_frames_do_not_depend_on_thread_timing(model, world, waypoints) -> None:
    first, second = SimCamera(camera(), model=model), SimCamera(camera(), model=model)
    for q in waypoints[:3]:
        a, _ = first.frame(world, q, stamp_nanos=0)
        b, _ = second.frame(world, q, stamp_nanos=0)
        np.testing.assert_array_equal(a.colour, b.colour)
        np.testing.assert_array_equal(a.depth, b.depth)


def test_the_arm_is_rendered_when_in_view(model, world) -> None:
    cam = camera()
    renderer = TwinRenderer(cam, model=model)
    from telepick.robot.scan import HOME_POSITIONS_RAD, look_at

    q = np.array(HOME_POSITIONS_RAD)
    tool0 = world.world_from_base @ model.base_from_tool0(q)
    eye = tool0[:3, 3] + np.array([0.5, 0.3, -0.1])
    result = renderer.render(look_at(eye, tool0[:3, 3]), world, arm_q=q)
    assert renderer.last_robot_pixels > 100
    assert result.robot_pixels == renderer.last_robot_pixels


def test_prior_differs_from_truth_by_the_hand_eye_error(model, world, waypoints) -> None:
    cam = camera()
    sim = SimCamera(cam, model=model)
    frame, true = sim.frame(world, waypoints[0], stamp_nanos=0)
    prior = np.asarray(frame.world_from_camera)
    delta = np.linalg.inv(prior) @ true
    angle = np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
    assert angle == pytest.approx(cam.hand_eye.error_rotation_deg, abs=1e-6)
    assert np.linalg.norm(delta[:3, 3]) == pytest.approx(cam.hand_eye.error_translation_m, abs=1e-9)
    exact = SimCamera(camera().model_copy(update={"hand_eye": cam.hand_eye.model_copy(update={"error_translation_m": 0.0, "error_rotation_deg": 0.0})}), model=model)
    frame, true = exact.frame(world, waypoints[0], stamp_nanos=0)
    np.testing.assert_allclose(np.asarray(frame.world_from_camera), true, atol=1e-12)


def test_sensor_noise_depends_on_the_callers_generator_only() -> None:
    """The same seed gives the same noise whether or not this process has drawn noise of that
    size before (the twin's scenes are then the same in any process, in any order)."""
    from telepick.capture.render import _noise

    shape = (61, 67)  # a size no other test draws
    first = _noise("normal", shape, np.random.default_rng(1)).copy()  # makes the bank
    _noise("normal", shape, np.random.default_rng(99))
    assert np.array_equal(_noise("normal", shape, np.random.default_rng(1)), first)
