"""Fixtures of the capture tests: the UR5e model and one twin cell."""

from __future__ import annotations

import pytest

from telepick.robot.kinematics import RobotModel
from telepick.robot.world import CellWorld, build_world


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel()


@pytest.fixture(scope="module")
def world() -> CellWorld:
    return build_world(seed=3, object_count=5)
