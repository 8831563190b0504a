"""The home pose, every scan waypoint and the motion between them are free of collisions.

Checked with the planner's coal checker (arm + gripper against floor, ceiling, walls, table, the
seed's objects and themselves, with its clearance margins): the straight joint segments between
the waypoints and the timed spline the robot really drives, both sampled densely.
"""

from __future__ import annotations

import numpy as np
import pytest

from telepick.robot.kinematics import RobotModel
from telepick.robot.scan import HOME_POSITIONS_RAD, default_rings, scan_trajectory, scan_waypoints
from telepick.robot.trajectory import JointSpline
from telepick.robot.world import CellWorld, build_world

collision = pytest.importorskip("telepick.planner.collision")


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel()


@pytest.fixture(scope="module")
def world() -> CellWorld:
    return build_world(seed=3, object_count=5)


@pytest.fixture(scope="module")
def checker(model: RobotModel, world: CellWorld):
    obstacles = [collision.ConvexObstacle(b.name, b.hull_vertices, b.world_from_body) for b in world.objects]
    cell = collision.CellModel(world.world_from_base, collision.default_boxes(world.layout), obstacles=obstacles)
    return collision.CollisionChecker(model, cell)


def _dense(path: np.ndarray, resolution_rad: float) -> np.ndarray:
    """The straight joint segments between consecutive rows, every ``resolution_rad`` at most."""
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        steps = max(int(np.ceil(np.abs(b - a).max() / resolution_rad)), 1)
        out.append(a + (b - a) * (np.arange(1, steps + 1)[:, None] / steps))
    return np.concatenate(out)


def test_home_pose_is_free(checker) -> None:
    assert checker.collisions(np.array(HOME_POSITIONS_RAD)) == []


def test_every_waypoint_and_segment_of_the_scan_is_free(model, world, checker) -> None:
    home = np.array(HOME_POSITIONS_RAD)
    times, positions, velocities = scan_trajectory(
        model, home, world_from_base=world.world_from_base, table_height_m=world.layout.table_height_m
    )
    assert len(positions) == 1 + sum(r.views for r in default_rings())  # no view left out
    for index, q in enumerate(positions):
        assert checker.collisions(q) == [], f"waypoint {index}"
    # Straight segments (home -> first view included), 0.01 rad apart.
    for q in _dense(positions, 0.01):
        assert checker.is_valid(q), f"straight segment at {np.round(q, 3)}: {checker.collisions(q)}"
    # The spline as the robot drives it, sampled so that no joint moves more than 0.01 rad.
    spline = JointSpline.through(times, positions, velocities)
    samples = spline.sample(np.linspace(0.0, times[-1], 4000))[0]
    assert np.abs(np.diff(samples, axis=0)).max() < 0.01
    bad = [q for q in samples if not checker.is_valid(q)]
    assert not bad, f"{len(bad)} spline samples collide, e.g. {checker.collisions(bad[0])}"


def test_a_vetoed_branch_is_replaced_by_another_free_one(model, world, checker) -> None:
    # Refuse the default branch (elbow negative): the scan comes out on another, still complete.
    def elbow_positive(q: np.ndarray) -> bool:
        return bool(q[2] > 0) and checker.is_valid(q)

    path = scan_waypoints(
        model, world_from_base=world.world_from_base, table_height_m=world.layout.table_height_m, is_valid=elbow_positive
    )
    assert len(path) == sum(r.views for r in default_rings())
    assert all(elbow_positive(q) for q in _dense(path, 0.02))
    with pytest.raises(ValueError, match="not reachable"):
        scan_waypoints(model, world_from_base=world.world_from_base, table_height_m=0.4, is_valid=lambda q: False)
