"""The robot service with the ``ur`` driver on the emulated controller (InMemoryBus)."""

from __future__ import annotations

import asyncio
import contextlib
import logging

import numpy as np
import pytest

from telepick import keys
from telepick.bus import InMemoryBus
from telepick.messages import JointState, RobotMode, Trajectory
from telepick.messages.robot_sim import (
    ExecuteProgress,
    ExecuteState,
    GripperCommand,
    GripperState,
    StopCommand,
)
from telepick.robot import service
from telepick.robot.config import RobotSettings
from telepick.robot.kinematics import JOINT_NAMES, ur5e_limits
from telepick.robot.trajectory import time_parameterise

pytest.importorskip("rtde_control")


def ur_settings(host: str) -> RobotSettings:
    return RobotSettings(
        driver="ur",
        ur={
            "host": host,
            "servo_rate_hz": 250.0,
            "protective_stop_wait_s": 0.35,
            "stall_grace_s": 1.0,
            "stale_after_s": 0.5,  # a loaded CI host may pause a process for a few hundred ms
            "retry_s": 0.2,
            "step_timeout_s": 8.0,
        },
    )


async def with_ur_service(host: str, body) -> None:
    bus = InMemoryBus()
    task = asyncio.create_task(service.run(ur_settings(host), bus))
    try:
        sub = bus.subscribe(keys.robot_state("c1"), JointState)
        first = await sub.next(timeout_s=30)
        ready = await wait_state(bus, lambda s: s.robot_mode is RobotMode.RUNNING, 30)
        await body(bus, ready or first)
        assert not task.done(), "the service must still be running"
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def wait_state(bus: InMemoryBus, predicate, timeout_s: float) -> JointState | None:
    sub = bus.subscribe(keys.robot_state("c1"), JointState)
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    try:
        while loop.time() < deadline:
            state = await sub.next(timeout_s=max(deadline - loop.time(), 0.01))
            if predicate(state):
                return state
    except TimeoutError:
        return None
    finally:
        sub.close()
    return None


def planned(state: JointState, deltas: list[list[float]], speed: float = 0.3) -> Trajectory:
    q0 = np.asarray(state.positions_rad)
    path = np.vstack([q0, *[q0 + np.asarray(d) for d in deltas]])
    times, velocities = time_parameterise(path, ur5e_limits(), speed_fraction=speed)
    return Trajectory(stamp_nanos=0, joint_names=JOINT_NAMES, positions_rad=path[1:], times_from_start_s=times[1:],
                      velocities_rad_s=velocities[1:])


async def execute(bus: InMemoryBus, trajectory: Trajectory, timeout_s: float = 30) -> list[ExecuteProgress]:
    return [r async for r in bus.query(keys.robot_execute("c1"), ExecuteProgress, payload=trajectory, timeout_s=timeout_s)]


def test_ur_driver_executes_a_planned_trajectory_stops_and_grips(emulator) -> None:
    async def body(bus: InMemoryBus, state: JointState) -> None:
        sub = bus.subscribe(keys.robot_state("c1"), JointState)
        stamps = [(await sub.next(timeout_s=5)).stamp_nanos for _ in range(100)]
        sub.close()
        assert all(b >= a for a, b in zip(stamps, stamps[1:], strict=False))
        print(f"JointState rate from the ur driver: {99 / ((stamps[-1] - stamps[0]) / 1e9):.0f} Hz")
        trajectory = planned(state, [[0.2, -0.1, 0.1, 0, 0, 0], [0.3, 0.0, 0.15, 0.1, -0.1, 0.2]])
        replies = await execute(bus, trajectory)
        assert replies[-1].state is ExecuteState.SUCCEEDED, replies[-1].message
        assert len(replies) >= 3
        goal = np.asarray(trajectory.positions_rad[-1])
        reached = np.asarray(emulator.status()["q"])
        print(f"ur driver final error: {np.abs(reached - goal).max():.2e} rad")
        assert np.abs(reached - goal).max() < 1e-3
        # A stop on the bus ends a long trajectory early.
        now = await wait_state(bus, lambda s: True, 5)
        replies = bus.query(keys.robot_execute("c1"), ExecuteProgress, payload=planned(now, [[-0.8, 0, 0, 0, 0, 0]], 0.2), timeout_s=30)
        assert (await replies.next(timeout_s=10)).state is ExecuteState.RUNNING
        await asyncio.sleep(0.4)
        bus.publish(keys.robot_stop("c1"), StopCommand(stamp_nanos=0, reason="operator"))
        rest = [r async for r in replies]
        assert rest[-1].state is ExecuteState.STOPPED and 0 < rest[-1].fraction < 0.9
        # the arm comes to rest (0.1 s at 10 rad/s^2 on a quiet machine; a loaded one lags)
        for _ in range(30):
            await asyncio.sleep(0.1)
            if np.abs(emulator.status()["qd"]).max() == 0.0:
                break
        assert np.abs(emulator.status()["qd"]).max() == 0.0
        # The gripper through the URCap socket: closes on an object 40 mm wide.
        assert emulator.control("gripper_object 0.04") == "ok"
        command = GripperCommand(stamp_nanos=0, width_m=0.0, speed_m_s=0.15, force_n=50)
        (grip,) = [r async for r in bus.query(keys.robot_gripper("c1"), GripperState, payload=command, timeout_s=15)]
        assert grip.state is ExecuteState.SUCCEEDED and grip.holding == "object"
        assert grip.width_m == pytest.approx(0.04, abs=0.001)

    asyncio.run(with_ur_service(emulator.host, body))


FAULTS = ["protective_stop", "emergency_stop", "drop_sockets", "stall 0.9", "stall 3.0", "forget_recipes"]


def test_each_fault_ends_in_a_safe_stop_and_an_automatic_logged_recovery(emulator, caplog) -> None:
    caplog.set_level(logging.INFO, logger="telepick.robot")

    async def body(bus: InMemoryBus, state: JointState) -> None:
        for fault in FAULTS:
            caplog.clear()
            now = await wait_state(bus, lambda s: s.robot_mode is RobotMode.RUNNING, 30)
            assert now is not None, f"not ready before {fault}"
            replies = bus.query(keys.robot_execute("c1"), ExecuteProgress, payload=planned(now, [[0.5, 0, 0, 0, 0, 0]], 0.2), timeout_s=60)
            assert (await replies.next(timeout_s=10)).state is ExecuteState.RUNNING
            await asyncio.sleep(0.3)
            assert emulator.control(fault) == "ok"
            if fault == "emergency_stop":
                await asyncio.sleep(0.5)
                assert emulator.status()["robot_mode"] == "POWER_OFF"
                emulator.control("release_emergency_stop")
            rest = [r async for r in replies]
            assert rest[-1].state in (ExecuteState.FAILED, ExecuteState.STOPPED), (fault, rest[-1])
            assert await wait_state(bus, lambda s: s.robot_mode is not RobotMode.RUNNING, 10) is not None
            halted = await wait_state(bus, lambda s: s.robot_mode is RobotMode.RUNNING, 30)
            assert halted is not None, f"no recovery from {fault}"
            assert np.abs(emulator.status()["qd"]).max() == 0.0
            text = "\n".join(r.getMessage() for r in caplog.records)
            assert "recovery:" in text and "ready" in text, (fault, text)
            # The arm moves again after the recovery.
            again = await execute(bus, planned(halted, [[-0.1, 0, 0, 0, 0, 0]], 0.3))
            assert again[-1].state is ExecuteState.SUCCEEDED, (fault, again[-1].message)
            print(f"{fault}: " + " | ".join(m for m in text.splitlines() if "recovery:" in m))

    asyncio.run(with_ur_service(emulator.host, body))
