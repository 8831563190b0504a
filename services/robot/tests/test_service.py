"""The robot service on InMemoryBus: state stream, execute with progress, refusals, stop, gripper."""

from __future__ import annotations

import asyncio
import contextlib

import numpy as np
import pytest

from telepick import keys
from telepick.bus import InMemoryBus
from telepick.errors import QueryError
from telepick.messages import JointState, Trajectory
from telepick.messages.robot_sim import (
    ExecuteProgress,
    ExecuteState,
    GripperCommand,
    GripperState,
    StopCommand,
    World,
)
from telepick.robot import service
from telepick.robot.config import RobotSettings
from telepick.robot.kinematics import JOINT_NAMES


def settings() -> RobotSettings:
    return RobotSettings(sim={"world": {"seed": 1, "object_count": 3}})


async def with_service(body) -> None:
    bus = InMemoryBus()
    task = asyncio.create_task(service.run(settings(), bus))
    try:
        state_sub = bus.subscribe(keys.robot_state("c1"), JointState)
        first = await state_sub.next(timeout_s=10)
        await body(bus, first)
        assert not task.done(), "the service must still be running"
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def move(state: JointState, delta: list[float], at_s: float) -> Trajectory:
    goal = np.asarray(state.positions_rad) + delta
    return Trajectory(stamp_nanos=0, joint_names=JOINT_NAMES, positions_rad=goal[None], times_from_start_s=np.array([at_s]))


def test_execute_replies_with_progress_then_the_outcome() -> None:
    async def body(bus: InMemoryBus, first: JointState) -> None:
        replies = [r async for r in bus.query(keys.robot_execute("c1"), ExecuteProgress, payload=move(first, [0.2, 0, 0, 0, 0, 0], 0.5), timeout_s=10)]
        assert replies[-1].state is ExecuteState.SUCCEEDED
        assert all(r.state is ExecuteState.RUNNING for r in replies[:-1]) and len(replies) >= 3
        assert replies[-1].fraction == pytest.approx(1.0)
        world = await bus.subscribe(keys.sim_world("c1"), World).next(timeout_s=5)
        assert len([b for b in world.bodies if not b.static]) == 3

    asyncio.run(with_service(body))


def test_state_is_published_at_robot_rate() -> None:
    async def body(bus: InMemoryBus, first: JointState) -> None:
        sub = bus.subscribe(keys.robot_state("c1"), JointState)
        stamps = []
        for _ in range(60):
            stamps.append((await sub.next(timeout_s=5)).stamp_nanos)
        rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9)
        assert rate > 100  # nominal 250 Hz; a loaded CI machine may lose some ticks

    asyncio.run(with_service(body))


def test_refused_and_malformed_requests_get_error_replies_and_the_service_lives() -> None:
    async def body(bus: InMemoryBus, first: JointState) -> None:
        with pytest.raises(QueryError, match="velocity limit"):
            [r async for r in bus.query(keys.robot_execute("c1"), ExecuteProgress, payload=move(first, [3.0, 0, 0, 0, 0, 0], 0.2))]
        # A payload of another schema, and raw garbage on the command streams.
        with pytest.raises(QueryError, match="expected schema"):
            [r async for r in bus.query(keys.robot_execute("c1"), ExecuteProgress, payload=StopCommand(stamp_nanos=0))]
        bus.publish_raw(keys.robot_stop("c1"), b"\xc1garbage")
        bus.publish_raw(keys.robot_gripper("c1"), b"\x93\x01\x02")
        await asyncio.sleep(0.05)
        replies = [r async for r in bus.query(keys.robot_execute("c1"), ExecuteProgress, payload=move(first, [0.05, 0, 0, 0, 0, 0], 0.2), timeout_s=10)]
        assert replies[-1].state is ExecuteState.SUCCEEDED

    asyncio.run(with_service(body))


def test_stop_on_the_bus_ends_the_trajectory_as_stopped() -> None:
    async def body(bus: InMemoryBus, first: JointState) -> None:
        replies = bus.query(keys.robot_execute("c1"), ExecuteProgress, payload=move(first, [1.0, 0, 0, 0, 0, 0], 3.0), timeout_s=10)
        assert (await replies.next(timeout_s=5)).state is ExecuteState.RUNNING
        await asyncio.sleep(0.3)
        bus.publish(keys.robot_stop("c1"), StopCommand(stamp_nanos=0, reason="operator"))
        rest = [r async for r in replies]
        assert rest[-1].state is ExecuteState.STOPPED
        assert 0 < rest[-1].fraction < 0.5
        state = await bus.subscribe(keys.robot_state("c1"), JointState).next(timeout_s=5)
        assert np.all(np.asarray(state.velocities_rad_s) == 0)

    asyncio.run(with_service(body))


def test_gripper_query_moves_the_fingers() -> None:
    async def body(bus: InMemoryBus, first: JointState) -> None:
        command = GripperCommand(stamp_nanos=0, width_m=0.04, speed_m_s=0.15)
        (reply,) = [r async for r in bus.query(keys.robot_gripper("c1"), GripperState, payload=command, timeout_s=10)]
        assert reply.width_m == pytest.approx(0.04, abs=1e-6)
        assert reply.holding is None

    asyncio.run(with_service(body))
