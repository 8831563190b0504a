"""The planner's modules: IK, grasps, collision-aware planning, timing and one pick and place in the twin."""

from __future__ import annotations

import numpy as np
import pytest

from telepick.objectdb.files import sample_surface
from telepick.planner.collision import CellModel, CollisionChecker, default_boxes
from telepick.planner.grasps import GripperGeometry, antipodal_grasps
from telepick.planner.ik import IkSolver
from telepick.planner.plan import PlanningError, plan_motion
from telepick.planner.sequence import SequenceError, Sequencer, place_centre
from telepick.planner.timing import time_path
from telepick.robot.kinematics import RobotModel, ur5e_limits
from telepick.robot.scan import scan_waypoints
from telepick.robot.trajectory import JointSpline, check_limits
from telepick.robot.world import box_mesh, build_world


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel()


@pytest.fixture(scope="module")
def world():
    return build_world(seed=3, object_count=3)


@pytest.fixture(scope="module")
def start(model: RobotModel, world) -> np.ndarray:
    return scan_waypoints(model, world_from_base=world.world_from_base, table_height_m=0.4)[-1]


def test_ik_round_trips_and_prefers_the_nearest_solution(model: RobotModel) -> None:
    ik = IkSolver.for_tcp(model)
    rng = np.random.default_rng(0)
    for _ in range(30):
        q = rng.uniform(-np.pi, np.pi, 6)
        target = model.base_from_tcp(q)
        solutions = ik.solve_all(target, near=q)
        assert solutions, "a pose the arm reached must have an IK solution"
        for solution in solutions:
            np.testing.assert_allclose(model.base_from_tcp(solution), target, atol=1e-6)
        np.testing.assert_allclose(solutions[0], q, atol=1e-5)


def test_ik_refuses_a_pose_out_of_reach(model: RobotModel) -> None:
    far = np.eye(4)
    far[:3, 3] = [1.5, 0.0, 0.2]
    assert IkSolver.for_tcp(model).solve_all(far, near=np.zeros(6)) == []


def _box_grasps(size: tuple[float, float, float]):
    vertices, triangles = box_mesh(size)
    points, normals, _ = sample_surface(vertices, triangles, count=4000)
    return antipodal_grasps(points, normals)


def test_box_grasps_close_across_a_side_within_the_stroke() -> None:
    grasps = _box_grasps((0.04, 0.06, 0.10))
    assert grasps
    widths = {round(g.width_m, 3) for g in grasps}
    assert widths <= {0.04, 0.06}  # across the 40 or 60 mm sides; 100 mm exceeds the stroke
    for grasp in grasps[:50]:
        axis = grasp.object_from_tcp[:3, 0]
        assert np.max(np.abs(axis)) > np.cos(np.arctan(0.4))  # closing along a face normal: in the cone


def test_a_box_wider_than_the_stroke_has_no_grasp_across_it() -> None:
    stroke = GripperGeometry().max_width_m
    grasps = _box_grasps((0.10, 0.12, 0.03))
    assert all(g.width_m < stroke for g in grasps)
    assert all(abs(g.object_from_tcp[2, 0]) > 0.98 for g in grasps)  # only across the 30 mm height


def test_a_sphere_offers_no_antipodal_grasp_beyond_the_stroke() -> None:
    rng = np.random.default_rng(1)
    normals = rng.normal(size=(3000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    assert antipodal_grasps(normals * 0.06, normals) == []  # 120 mm across


def _cell_with_objects(world) -> CellModel:
    points = np.concatenate([b.surface_points @ b.world_from_body[:3, :3].T + b.world_from_body[:3, 3] for b in world.objects])
    return CellModel(world_from_base=world.world_from_base, boxes=default_boxes(), cloud_points=points)


def test_a_plan_never_crosses_the_cell_model(model: RobotModel, world, start: np.ndarray) -> None:
    checker = CollisionChecker(model, _cell_with_objects(world))
    ik = IkSolver.for_tcp(model)
    base_from_world = np.linalg.inv(world.world_from_base)
    rng = np.random.default_rng(2)
    planned = 0
    for _ in range(8):
        target = np.eye(4)
        target[:3, :3] = np.diag([1.0, -1.0, -1.0])
        target[:3, 3] = [*rng.uniform(-0.3, 0.3, 2), 0.5]
        goals = [q for q in ik.solve_all(base_from_world @ target, near=start) if checker.is_valid(q)]
        if not goals:
            continue
        result = plan_motion(checker, start, goals[0], limits=ur5e_limits())
        timed = time_path(result.path, ur5e_limits())
        check_limits(JointSpline.through(timed.times_s, timed.positions_rad, timed.velocities_rad_s), ur5e_limits(), list("abcdef"))
        # Every executed sample, not only the waypoints, is free.
        assert all(checker.is_valid(q) for q in timed.positions_rad)
        planned += 1
    assert planned >= 4


def test_a_goal_inside_the_table_is_refused_with_the_reason(model: RobotModel, world, start: np.ndarray) -> None:
    checker = CollisionChecker(model, _cell_with_objects(world))
    ik = IkSolver.for_tcp(model)
    inside = np.eye(4)
    inside[:3, :3] = np.diag([1.0, -1.0, -1.0])
    inside[:3, 3] = [0.1, 0.1, 0.38]  # the TCP inside the table top
    goal = ik.solve(np.linalg.inv(world.world_from_base) @ inside, near=start)
    assert goal is not None
    with pytest.raises(PlanningError, match="goal configuration is in collision.*table_top"):
        plan_motion(checker, start, goal, limits=ur5e_limits())


def test_an_unreachable_place_is_refused_with_a_clear_reason(model: RobotModel, world, start: np.ndarray) -> None:
    from telepick.planner.sequence import HeldObject

    body = world.objects[0]
    sequencer = Sequencer(model, _cell_with_objects(world), ur5e_limits())
    held = HeldObject(body.name, body.hull_vertices, np.eye(4), body.world_from_body.copy(), 0.04)
    with pytest.raises(SequenceError, match="cannot place .* at \\(1.500"):
        sequencer.plan_place(start, held, np.array([1.5, 0.0, 0.4]))


def _pick_and_place(model: RobotModel, start: np.ndarray, world, body, believed: np.ndarray, target: np.ndarray):
    """Plan and run, on the sim driver, a pick of ``body`` believed at ``believed`` and a place at
    ``target``; returns the place plan and where the body lies afterwards."""
    from telepick.messages import Trajectory
    from telepick.messages.robot_sim import ExecuteState, GripperCommand
    from telepick.robot.kinematics import JOINT_NAMES
    from telepick.robot.sim import SimDriver

    driver = SimDriver(model=model, world=world, limits=ur5e_limits(), initial_positions_rad=start, epoch_nanos=0)
    sequencer = Sequencer(model, _cell_with_objects(world), ur5e_limits())
    points, normals, _ = sample_surface(body.vertices, body.triangles, count=5000)

    def run(steps) -> None:
        for step in steps:
            if step.path is not None:
                p = step.path
                motion = driver.start(Trajectory(stamp_nanos=0, joint_names=JOINT_NAMES, positions_rad=p.positions_rad,
                                                 times_from_start_s=p.times_s, velocities_rad_s=p.velocities_rad_s))  # fmt: skip
                driver.advance(p.duration_s + 0.02)
                assert motion.outcome is ExecuteState.SUCCEEDED, (step.name, motion.message)
            else:
                gripper = driver.start_gripper(GripperCommand(stamp_nanos=0, width_m=step.gripper_width_m, speed_m_s=0.15))
                while not gripper.done.is_set():
                    driver.advance(0.01)

    pick = sequencer.plan_pick(driver.q, instance_id=body.name, world_from_object=believed,
                               grasps=antipodal_grasps(points, normals), vertices_in_object=body.hull_vertices,
                               centre_in_object=place_centre(points, body.vertices))  # fmt: skip
    run(pick.steps)
    assert world.holding == body.name
    place = sequencer.plan_place(driver.q, pick.held, target)
    run(place.steps)
    assert world.holding is None
    expected = place.world_from_object[2, 3] - sequencer.settings.place_drop_m
    return place, world.body(body.name).world_from_body, expected


def test_one_pick_and_place_in_the_twin(model: RobotModel, start: np.ndarray) -> None:
    world = build_world(seed=5, object_count=3)
    body = world.objects[-1]
    target = np.array([-0.25, 0.2, 0.4])
    _, lying, expected = _pick_and_place(model, start, world, body, body.world_from_body.copy(), target)
    box_centre = (body.vertices.min(axis=0) + body.vertices.max(axis=0)) / 2
    centre = lying[:3, :3] @ box_centre + lying[:3, 3]
    assert np.linalg.norm(centre[:2] - target[:2]) < 0.005  # the object's centre stands on the target
    assert abs(lying[2, 3] - expected) < 0.005


def test_a_part_picked_turned_about_its_near_symmetry_still_lands_on_the_target(model: RobotModel, start: np.ndarray) -> None:
    """T-LESS part 25 is symmetric under a half turn about a vertical axis 4 mm off its box's
    centre, but for a small feature; a detection may report it so turned. With its box's centre
    set on the target that centre would land 8 mm off; :func:`place_centre` keeps it near."""
    from scipy.spatial import cKDTree

    from telepick.detector.detector import near_symmetries

    world = build_world(seed=1, object_count=1, object_names=["tless_obj_25"])
    body = world.objects[0]
    points, _, _ = sample_surface(body.vertices, body.triangles, count=5000)
    turn = near_symmetries(points, cKDTree(points), 0.05, 1)[0]
    box_centre = (body.vertices.min(axis=0) + body.vertices.max(axis=0)) / 2
    assert np.linalg.norm(turn[:3, :3] @ box_centre + turn[:3, 3] - box_centre) > 0.007  # the twin moves it
    target = np.array([0.2, 0.15, 0.4])
    _, lying, _ = _pick_and_place(model, start, world, body, body.world_from_body @ turn, target)
    lies_at = lying[:3, :3] @ box_centre + lying[:3, 3]
    assert np.linalg.norm(lies_at[:2] - target[:2]) < 0.005  # 8.1 mm with the box centre set on the target


def test_the_fast_collision_states_agree_with_the_exhaustive_check(model: RobotModel, world, start: np.ndarray) -> None:
    """Each (mode, holding) state's broad phase says what every pair checked one by one says."""
    checker = CollisionChecker(model, _cell_with_objects(world))
    body = world.objects[0]
    rng = np.random.default_rng(4)
    configurations = [start + rng.normal(scale=0.6, size=6) for _ in range(40)]
    seen_collision = seen_free = 0
    for offset in (0.0, 0.05):  # the held object moved in the gripper: no rebuild, same answers
        placement = np.eye(4)
        placement[:3, 3] = [0.0, 0.0, 0.03 + offset]
        for holding in (False, True):
            if holding:
                checker.attach(body.hull_vertices, placement)
            else:
                checker.detach()
            for mode in ("free", "contact", "free"):
                checker.set_mode(mode)
                for q in configurations:
                    valid = checker.is_valid(q)
                    assert valid == (not checker.collisions(q)), (mode, holding, offset)
                    seen_collision += not valid
                    seen_free += valid
    assert seen_collision and seen_free


def test_moving_a_held_object_in_the_gripper_is_what_attaching_it_there_fresh_is(model: RobotModel, world, start: np.ndarray) -> None:
    cell = _cell_with_objects(world)
    body = world.objects[0]
    first, there = np.eye(4), np.eye(4)
    first[:3, 3] = [0.0, 0.0, 0.03]
    there[:3, 3] = [0.0, 0.04, 0.08]
    moved = CollisionChecker(model, cell)
    moved.attach(body.hull_vertices, first)
    moved.attach(body.hull_vertices, there)  # same shape: moved, not rebuilt
    fresh = CollisionChecker(model, cell)
    fresh.attach(body.hull_vertices, there)
    rng = np.random.default_rng(5)
    answers = []
    for q in (start + rng.normal(scale=0.6, size=6) for _ in range(60)):
        answers.append(fresh.is_valid(q))
        assert moved.is_valid(q) == answers[-1]
    assert any(answers) and not all(answers)


def test_the_vectorised_ik_finds_every_solution_the_scalar_one_does(model: RobotModel) -> None:
    ik = IkSolver.for_tcp(model)
    rng = np.random.default_rng(6)
    q = rng.uniform(-3.0, 3.0, (60, 6))
    targets = np.array([model.base_from_tcp(x) for x in q])
    solutions, valid = ik.solve_batch(targets, near=q)
    assert valid.any(axis=1).all()
    for index in range(len(q)):
        found = solutions[index][valid[index]]
        for solution in found:
            np.testing.assert_allclose(model.base_from_tcp(solution), targets[index], atol=1e-6)
        for expected in ik.solve_all(targets[index], near=q[index]):
            assert np.abs(found - expected).max(axis=1).min() < 1e-6
    far = np.eye(4)
    far[:3, 3] = [1.5, 0.0, 0.2]
    assert not ik.solve_batch(far[None], near=np.zeros(6))[1].any()


def test_the_place_centre_is_the_box_centre_unless_a_near_symmetry_moves_it() -> None:
    import open3d as o3d

    def part(*boxes: tuple[tuple[float, float, float], tuple[float, float, float]]) -> tuple[np.ndarray, np.ndarray]:
        mesh = o3d.geometry.TriangleMesh()
        for size, at in boxes:
            mesh += o3d.geometry.TriangleMesh.create_box(*size).translate(at)
        vertices, triangles = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
        return sample_surface(vertices, triangles, count=20000)[0], vertices

    body = ((0.06, 0.04, 0.04), (-0.03, -0.02, -0.02))  # centred on the origin
    points, vertices = part(body)
    assert np.allclose(place_centre(points, vertices), 0.0, atol=3e-4)  # symmetric about its centre
    # A small nub at one end: the box's centre moves 2.5 mm towards it; a half turn about z (through
    # the body) is a near-symmetry that moves it back by 5 mm: the place centre lies on its axis.
    points, vertices = part(body, ((0.005, 0.01, 0.01), (0.03, -0.005, -0.005)))
    box_centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    centre = place_centre(points, vertices)
    assert abs(box_centre[0] - 0.0025) < 1e-6 and -0.0005 < centre[0] < 0.0020
    # An L: no near-symmetry, the box's centre stays.
    points, vertices = part(((0.08, 0.02, 0.02), (0.0, 0.0, 0.0)), ((0.02, 0.03, 0.02), (0.0, 0.02, 0.0)))
    box_centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    assert np.allclose(place_centre(points, vertices), box_centre, atol=1e-6)


def test_demo_targets_are_free_and_reachable_with_the_tool_pointing_down(model: RobotModel, world) -> None:
    from telepick.planner.demo import choose_target
    from telepick.robot.kinematics import ur5e_limits

    ik = IkSolver.for_tcp(model, ur5e_limits())
    base_from_world = np.linalg.inv(world.world_from_base)
    rng = np.random.default_rng(4)
    occupied = rng.uniform([-0.5, -0.3], [0.5, 0.3], (40, 2))
    for _ in range(40):
        xy = choose_target(occupied, radius_m=0.04, avoid_xy=[], rng=rng)
        assert xy is not None
        assert np.min(np.linalg.norm(occupied - xy, axis=1)) > 0.07  # radius + clearance
        down = np.eye(4)
        down[:3, :3] = np.diag([1.0, -1.0, -1.0])
        down[:3, 3] = [xy[0], xy[1], 0.55]  # the TCP above a part on the table
        assert ik.solve_all(base_from_world @ down, near=np.zeros(6)), xy
    inner = np.eye(4)
    inner[:3, :3] = np.diag([1.0, -1.0, -1.0])
    inner[:3, 3] = [0.1, -0.074, 0.55]  # a target the demo once chose: inside the shoulder offset
    assert not ik.solve_all(base_from_world @ inner, near=np.zeros(6))
