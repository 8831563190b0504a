"""The sim driver: follows trajectories within limits, refuses others, stops, grasps, releases."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from telepick.messages import Trajectory
from telepick.messages.robot_sim import ExecuteState, GripperCommand
from telepick.robot.kinematics import JOINT_NAMES, RobotModel, ur5e_limits
from telepick.robot.scan import HOME_POSITIONS_RAD
from telepick.robot.sim import SimDriver
from telepick.robot.trajectory import TrajectoryRejected
from telepick.robot.world import build_world

HOME = np.array(HOME_POSITIONS_RAD)


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel()


def make_driver(model: RobotModel, **kwargs) -> SimDriver:
    return SimDriver(
        model=model,
        world=build_world(seed=2, object_count=4),
        limits=ur5e_limits(),
        initial_positions_rad=HOME,
        epoch_nanos=0,
        **kwargs,
    )


def trajectory(points: list, times: list) -> Trajectory:
    return Trajectory(
        stamp_nanos=0, joint_names=JOINT_NAMES, positions_rad=np.array(points, float), times_from_start_s=np.array(times, float)
    )


def test_follows_a_trajectory_to_its_end(model: RobotModel) -> None:
    driver = make_driver(model)
    goal = HOME + [0.4, -0.2, 0.3, 0.1, 0.0, -0.5]
    motion = driver.start(trajectory([HOME + (goal - HOME) / 2, goal], [1.0, 2.0]))
    speeds = []
    for _ in range(220):
        driver.advance(0.01)
        speeds.append(np.abs(driver.qd).max())
    assert motion.outcome is ExecuteState.SUCCEEDED
    np.testing.assert_allclose(driver.q, goal, atol=1e-9)
    assert max(speeds) <= np.pi + 1e-9
    assert driver.cycles == 220 * 5  # 500 Hz control


@pytest.mark.parametrize(
    ("points", "times", "reason"),
    [
        ([HOME + [2.0, 0, 0, 0, 0, 0]], [0.3], "velocity limit of shoulder_pan_joint"),
        ([HOME + [0, 0, -0.5, 0, 0, 0]], [5.0], "position limit of elbow_joint"),
        ([HOME + [0.05, 0, 0, 0, 0, 0], HOME], [0.05, 0.1], "acceleration limit of shoulder_pan_joint"),
        ([HOME + [0.5, 0, 0, 0, 0, 0]], [0.0], "starts 0.5000 rad from the arm's position"),
    ],
)
def test_refuses_trajectories_beyond_the_limits(model: RobotModel, points, times, reason) -> None:
    driver = make_driver(model)
    with pytest.raises(TrajectoryRejected, match=reason):
        driver.start(trajectory(points, times))
    assert not driver.busy
    np.testing.assert_array_equal(driver.q, HOME)


def test_refuses_unknown_joints(model: RobotModel) -> None:
    driver = make_driver(model)
    bad = Trajectory(stamp_nanos=0, joint_names=["a", "b"], positions_rad=np.zeros((1, 2)), times_from_start_s=np.ones(1))
    with pytest.raises(TrajectoryRejected, match="not the UR5e's"):
        driver.validate(bad)


def test_stop_halts_within_one_control_cycle(model: RobotModel) -> None:
    driver = make_driver(model)
    motion = driver.start(trajectory([HOME + [1.0, 0, 0, 0, 0, 0]], [2.0]))
    driver.advance(1.0)
    assert np.abs(driver.qd).max() > 0.1
    driver.stop("test")
    halted = driver.q.copy()
    driver.advance(driver.dt)
    np.testing.assert_array_equal(driver.q, halted)
    assert np.all(driver.qd == 0)
    assert motion.outcome is ExecuteState.STOPPED
    assert not driver.busy


def _top_down_grasp(driver: SimDriver, model: RobotModel, name: str, lift_m: float = 0.0) -> np.ndarray:
    """Arm angles with the TCP pointing down at the object, fingers across its narrow side."""
    body = driver.world.body(name)
    vertices = body.vertices_in_world()
    centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    xy = vertices[:, :2] - centre[:2]
    _, _, axes = np.linalg.svd(xy, full_matrices=False)
    narrow = np.r_[axes[1], 0.0]  # close the fingers along the narrow horizontal axis
    z = np.array([0.0, 0.0, -1.0])
    world_from_tcp = np.eye(4)
    world_from_tcp[:3, :3] = np.c_[narrow, np.cross(z, narrow), z]
    top = vertices[:, 2].max()
    world_from_tcp[:3, 3] = [centre[0], centre[1], max(top - 0.015, driver.world.layout.table_height_m + 0.02) + lift_m]
    target = np.linalg.inv(driver.world.world_from_base) @ world_from_tcp
    q = model.inverse_kinematics(target, tool0_from_target=model.tool0_from_tcp, seed=np.array([0.0, -1.2, 1.6, 0.4, -1.6, 0.0]))
    assert q is not None
    return q


def test_grasp_attaches_and_release_drops_the_object(model: RobotModel) -> None:
    driver = make_driver(model)
    name = driver.world.objects[0].name
    body = driver.world.body(name)
    before = body.world_from_body.copy()
    driver.q = _top_down_grasp(driver, model, name)
    driver.gripper_width_m = 0.085
    grip = driver.start_gripper(GripperCommand(stamp_nanos=0, width_m=0.0, speed_m_s=0.1, force_n=50))
    driver.advance(1.0)
    assert grip.done.is_set()
    assert driver.world.holding == name
    assert 0.0 < driver.gripper_width_m < 0.085
    assert driver.state().gripper_holding == name
    # Carry it 15 cm sideways and 10 cm up.
    goal = _top_down_grasp(driver, model, name, lift_m=0.10)
    driver.world.update_held(driver.world_from_tcp())
    start_tcp = driver.world_from_tcp()
    driver.q = goal  # teleport up first (no collision model), then move sideways
    driver.world.update_held(driver.world_from_tcp())
    lifted = body.world_from_body.copy()
    np.testing.assert_allclose(lifted[2, 3] - before[2, 3], driver.world_from_tcp()[2, 3] - start_tcp[2, 3], atol=1e-6)
    sideways = goal + [0.25, 0, 0, 0, 0, 0]
    motion = driver.start(trajectory([sideways], [1.5]))
    driver.advance(1.6)
    assert motion.outcome is ExecuteState.SUCCEEDED
    moved = body.world_from_body.copy()
    assert np.linalg.norm(moved[:2, 3] - before[:2, 3]) > 0.05
    version = driver.world.version
    release = driver.start_gripper(GripperCommand(stamp_nanos=0, width_m=0.085, speed_m_s=0.15, force_n=50))
    driver.advance(1.0)
    assert release.done.is_set()
    assert driver.world.holding is None
    assert driver.world.version > version
    landed = body.vertices_in_world()
    assert landed[:, 2].min() == pytest.approx(driver.world.layout.table_height_m, abs=2e-3)
    np.testing.assert_allclose(body.world_from_body[:2, 3], moved[:2, 3], atol=0.03)


def test_closing_on_nothing_holds_nothing(model: RobotModel) -> None:
    driver = make_driver(model)
    state = asyncio.run(_close(driver))
    assert state.holding is None
    assert state.width_m == pytest.approx(0.0, abs=1e-9)


async def _close(driver: SimDriver):
    task = asyncio.create_task(driver.gripper(GripperCommand(stamp_nanos=0, width_m=0.0, speed_m_s=0.15)))
    while not task.done():
        driver.advance(0.05)
        await asyncio.sleep(0)
    return task.result()
