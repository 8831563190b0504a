"""The default scan path: reachable, within the limits, camera on the table; `scan` via the bus."""

from __future__ import annotations

import asyncio
import contextlib

import numpy as np

from telepick.bus import InMemoryBus
from telepick.messages.robot_sim import ExecuteState
from telepick.robot import service
from telepick.robot.cli import run_scan
from telepick.robot.config import RobotSettings
from telepick.robot.kinematics import JOINT_NAMES, RobotModel, ur5e_limits
from telepick.robot.scan import (
    DEFAULT_TOOL0_FROM_CAMERA,
    HOME_POSITIONS_RAD,
    default_rings,
    scan_trajectory,
)
from telepick.robot.trajectory import JointSpline, check_limits
from telepick.robot.world import build_world


def test_scan_is_complete_within_limits_and_looks_at_the_table() -> None:
    model, world = RobotModel(), build_world(seed=0, object_count=0)
    times, positions, velocities = scan_trajectory(
        model, np.array(HOME_POSITIONS_RAD), world_from_base=world.world_from_base, table_height_m=0.4
    )
    assert len(positions) == 1 + sum(r.views for r in default_rings())  # every view reachable
    spline = JointSpline.through(times, positions, velocities)
    check_limits(spline, ur5e_limits(), JOINT_NAMES)
    for q in spline.sample(np.linspace(0, times[-1], 60))[0]:
        camera = world.world_from_base @ model.base_from_tool0(q) @ DEFAULT_TOOL0_FROM_CAMERA
        axis, centre = camera[:3, 2], camera[:3, 3]
        assert axis[2] < -0.5  # looking down
        hit = centre + axis * (0.4 - centre[2]) / axis[2]
        assert np.hypot(hit[0], hit[1]) < 0.8  # the optical axis meets the table top or its edge
        assert 0.7 < centre[2] < 1.0  # the camera stays above the table, below the ceiling


def test_scan_command_runs_through_the_bus() -> None:
    async def main() -> None:
        bus = InMemoryBus()
        task = asyncio.create_task(service.run(RobotSettings(sim={"world": {"object_count": 1}}), bus))
        replies = []
        try:
            last = await run_scan(bus, speed=1.0, on_progress=replies.append)
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        assert last.state is ExecuteState.SUCCEEDED
        assert len(replies) > 5 and replies[0].fraction == 0.0

    asyncio.run(main())
