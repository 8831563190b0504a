"""Forward kinematics against the UR5e's published DH parameters; IK; the gripper's width."""

from __future__ import annotations

import numpy as np
import pytest

from telepick.robot.kinematics import (
    GRIPPER_MAX_WIDTH_M,
    RobotModel,
    dh_base_from_flange,
    ur5e_limits,
)

# base_link is the DH base turned half a turn about z (the ROS convention).
BASE_LINK_FROM_DH_BASE = np.diag([-1.0, -1.0, 1.0, 1.0])


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel()


def test_zero_pose_matches_the_published_dh_values(model: RobotModel) -> None:
    # d1=0.1625, a2=-0.425, a3=-0.3922, d4=0.1333, d5=0.0997, d6=0.0996.
    pose = model.base_from_tool0(np.zeros(6))
    expected = [0.425 + 0.3922, 0.1333 + 0.0996, 0.1625 - 0.0997]
    np.testing.assert_allclose(pose[:3, 3], expected, atol=1e-9)


def test_fk_matches_the_dh_chain_over_random_configurations(model: RobotModel) -> None:
    rng = np.random.default_rng(7)
    limits = ur5e_limits()
    for q in rng.uniform(limits.lower_rad, limits.upper_rad, size=(200, 6)):
        reference = BASE_LINK_FROM_DH_BASE @ dh_base_from_flange(q)
        np.testing.assert_allclose(model.base_from_tool0(q), reference, atol=1e-8)


def test_dh_reference_poses_hand_computed() -> None:
    # Shoulder lift and wrist 1 at -pi/2: the arm points straight up, the flange at d1 - a2 - a3 + d5.
    q = np.array([0.0, -np.pi / 2, 0.0, -np.pi / 2, 0.0, 0.0])
    position = dh_base_from_flange(q)[:3, 3]
    np.testing.assert_allclose(position, [0.0, -(0.1333 + 0.0996), 0.1625 + 0.425 + 0.3922 + 0.0997], atol=1e-9)


def test_tcp_is_the_offset_along_the_tool_axis(model: RobotModel) -> None:
    q = np.array([0.3, -1.2, 1.5, -1.0, -1.57, 0.2])
    tool0, tcp = model.base_from_tool0(q), model.base_from_tcp(q)
    np.testing.assert_allclose(tcp[:3, 3], tool0[:3, 3] + tool0[:3, 2] * 0.1454, atol=1e-9)


def test_ik_recovers_a_pose(model: RobotModel) -> None:
    q = np.array([0.3, -1.2, 1.5, -1.0, -1.57, 0.2])
    target = model.base_from_tcp(q)
    solution = model.inverse_kinematics(target, tool0_from_target=model.tool0_from_tcp, seed=q + 0.15)
    assert solution is not None
    np.testing.assert_allclose(model.base_from_tcp(solution), target, atol=1e-6)


def test_gripper_width_spans_the_85_mm_stroke(model: RobotModel) -> None:
    assert model.gripper_width(0.0) == pytest.approx(GRIPPER_MAX_WIDTH_M, abs=5e-4)
    assert model.gripper_width(0.8) < 1e-3
    for width in (0.01, 0.04, 0.07):
        assert model.gripper_width(model.gripper_angle(width)) == pytest.approx(width, abs=1e-4)
