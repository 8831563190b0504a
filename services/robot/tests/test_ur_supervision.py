"""Supervision, whatever the driver (here the sim): limits, speed cap, workspace box, heartbeat, stop."""

from __future__ import annotations

import asyncio
import contextlib

import numpy as np
import pytest

from telepick import keys
from telepick.bus import InMemoryBus
from telepick.errors import QueryError
from telepick.messages import Health, JointState, ServiceState, Trajectory
from telepick.messages.robot_sim import ExecuteProgress, ExecuteState
from telepick.robot import service
from telepick.robot.config import RobotSettings
from telepick.robot.kinematics import JOINT_NAMES, RobotModel
from telepick.robot.recovery import ControllerView, Fault, diagnose


def settings(**supervision) -> RobotSettings:
    return RobotSettings(sim={"world": {"seed": 1, "object_count": 0}}, supervision=supervision)


async def with_service(config: RobotSettings, body) -> None:
    bus = InMemoryBus()
    task = asyncio.create_task(service.run(config, bus))
    try:
        first = await bus.subscribe(keys.robot_state("c1"), JointState).next(timeout_s=10)
        await body(bus, first)
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def move(state: JointState, delta: list[float], at_s: float) -> Trajectory:
    goal = np.asarray(state.positions_rad) + delta
    return Trajectory(stamp_nanos=0, joint_names=JOINT_NAMES, positions_rad=goal[None], times_from_start_s=np.array([at_s]))


async def refused(bus: InMemoryBus, trajectory: Trajectory, match: str) -> None:
    with pytest.raises(QueryError, match=match):
        [r async for r in bus.query(keys.robot_execute("c1"), ExecuteProgress, payload=trajectory, timeout_s=10)]


def test_limits_refuse_out_of_range_commands_with_the_reason() -> None:
    async def body(bus: InMemoryBus, first: JointState) -> None:
        # Soft position limit of the shoulder pan joint: +-1 rad around 0.
        await refused(bus, move(first, [1.0, 0, 0, 0, 0, 0], 3.0), r"position limit of shoulder_pan_joint")
        # Speed scaling cap 0.5: 1.2 rad in 1 s needs ~1.8 rad/s > 0.5 * pi.
        await refused(bus, move(first, [0.4, 0, 0, 0, 0, 0], 0.3), r"velocity limit.*speed scaling cap 0\.5")
        # Workspace box: the TCP may not rise 5 cm above where it is.
        tcp = RobotModel().base_from_tcp(np.asarray(first.positions_rad))[:3, 3]
        assert tcp[2] > 0.3  # the hanging arm's TCP is below the base
        model = RobotModel()
        q = np.asarray(first.positions_rad)
        lift = next(d for d in (0.3, -0.3, 0.5, -0.5) if model.base_from_tcp(q + [0, d, 0, 0, 0, 0])[2, 3] < tcp[2] - 0.06)
        await refused(bus, move(first, [0, lift, 0, 0, 0, 0], 3.0), r"leaves the workspace box")
        # Within every limit, it runs.
        replies = [r async for r in bus.query(keys.robot_execute("c1"), ExecuteProgress, payload=move(first, [0.05, 0, 0, 0, 0, 0], 0.5), timeout_s=10)]
        assert replies[-1].state is ExecuteState.SUCCEEDED

    q0 = np.asarray(RobotSettings().sim.initial_positions_rad)
    tcp = RobotModel().base_from_tcp(q0)[:3, 3]
    config = settings(
        position_lower_rad=[q0[0] - 1.0, -6.28, -3.14, -6.28, -6.28, -6.28],
        position_upper_rad=[q0[0] + 0.5, 6.28, 3.14, 6.28, 6.28, 6.28],
        speed_scaling_cap=0.5,
        workspace_min_m=(-1.0, -1.0, float(tcp[2] - 0.05)),
        workspace_max_m=(1.0, 1.0, 1.0),
    )
    asyncio.run(with_service(config, body))


def test_heartbeat_watchdog_stops_the_arm_when_the_client_goes_silent() -> None:
    async def body(bus: InMemoryBus, first: JointState) -> None:
        beat = Health(stamp_nanos=0, service="planner", state=ServiceState.RUNNING, uptime_s=1.0)
        bus.publish(keys.robot_heartbeat("c1"), beat)
        await asyncio.sleep(0.05)
        replies = bus.query(keys.robot_execute("c1"), ExecuteProgress, payload=move(first, [0.6, 0, 0, 0, 0, 0], 3.0), timeout_s=10)
        assert (await replies.next(timeout_s=5)).state is ExecuteState.RUNNING
        for _ in range(5):  # the client beats for a while, then dies
            bus.publish(keys.robot_heartbeat("c1"), beat)
            await asyncio.sleep(0.1)
        rest = [r async for r in replies]
        assert rest[-1].state is ExecuteState.STOPPED and "heartbeat lost" in rest[-1].message
        assert rest[-1].fraction < 0.5
        # Without a fresh heartbeat, new motion is refused.
        now = await bus.subscribe(keys.robot_state("c1"), JointState).next(timeout_s=5)
        await refused(bus, move(now, [0.05, 0, 0, 0, 0, 0], 0.5), "no heartbeat")

    asyncio.run(with_service(settings(heartbeat="auto", heartbeat_timeout_s=0.3), body))


def test_stop_wins_over_a_trajectory_that_was_being_checked() -> None:
    """A stop that lands while a trajectory is checked cancels it; the driver hears the stop at once."""
    from telepick.robot.config import SupervisionSettings
    from telepick.robot.kinematics import ur5e_limits
    from telepick.robot.supervision import Supervisor
    from telepick.robot.trajectory import TrajectoryRejected

    stops: list[str] = []

    class Driver:
        joint_names = list(JOINT_NAMES)

        def stop(self, reason: str = "") -> None:
            stops.append(reason)

        async def execute(self, trajectory):
            yield "started"  # must never be reached

    supervisor = Supervisor(Driver(), settings=SupervisionSettings(), limits=ur5e_limits())  # type: ignore[arg-type]
    checked = supervisor.check
    supervisor.check = lambda trajectory: (checked(trajectory), supervisor.stop("operator"))  # type: ignore[method-assign]
    q0 = np.asarray(RobotSettings().sim.initial_positions_rad)
    trajectory = Trajectory(stamp_nanos=0, joint_names=JOINT_NAMES, positions_rad=np.vstack([q0, q0 + 0.01]),
                            times_from_start_s=np.array([0.0, 0.5]))

    async def run() -> None:
        with pytest.raises(TrajectoryRejected, match="a stop arrived"):
            [p async for p in supervisor.execute(trajectory)]

    asyncio.run(run())
    assert stops == ["operator"]


def test_diagnose_names_the_most_fundamental_fault() -> None:
    ok = ControllerView(True, True, True, 0.01, 7, 1, True)
    assert diagnose(ok) is None
    assert diagnose(ControllerView(False, True, True, 0.01, 7, 1, True)) is Fault.WORKER_DIED
    assert diagnose(ControllerView(True, False, True, None, None, None, False)) is Fault.CONNECTION_LOST
    assert diagnose(ControllerView(True, True, True, 0.5, 7, 3, False)) is Fault.STALLED
    assert diagnose(ControllerView(True, True, True, 0.01, 3, 7, False)) is Fault.EMERGENCY_STOP
    assert diagnose(ControllerView(True, True, True, 0.01, 7, 3, False)) is Fault.PROTECTIVE_STOP
    assert diagnose(ControllerView(True, True, True, 0.01, 3, 1, False)) is Fault.POWER_OFF
    assert diagnose(ControllerView(True, True, True, 0.01, 7, 1, False)) is Fault.PROGRAM_STOPPED


class _RecordingControl:
    """Stands in for ur-rtde's RTDEControlInterface: records the commands the worker sends."""

    def __init__(self) -> None:
        self.calls: list[str] = []

    def servoJ(self, *args: object) -> bool:  # noqa: N802 - ur-rtde's names
        self.calls.append("servoJ")
        return True

    def servoStop(self, *args: object) -> bool:  # noqa: N802
        self.calls.append("servoStop")
        return True

    def stopJ(self, *args: object) -> bool:  # noqa: N802
        self.calls.append("stopJ")
        return True


@pytest.mark.parametrize(
    ("state", "running", "expected"),
    [
        ({"receive": True, "age_s": 0.0, "q": [0.0] * 6, "status_bits": 2}, True, "servoStop"),
        ({"receive": True, "age_s": 5.0, "q": [0.0] * 6, "status_bits": 2}, True, "servoStop"),  # stale
        ({"receive": False}, False, "stopJ"),  # the receive stream is down: the arm may still move
        ({"receive": True, "age_s": 0.0, "q": [0.0] * 6, "status_bits": 0}, False, None),  # program stopped
    ],
)
def test_a_stop_is_sent_unless_a_fresh_state_shows_the_program_stopped(state: dict, running: bool, expected: str | None) -> None:
    from multiprocessing import Pipe

    from telepick.robot.ur_worker import WorkerConfig, _Worker

    ours, theirs = Pipe()
    worker = _Worker(theirs, WorkerConfig(host="127.0.0.1"))
    worker.control = _RecordingControl()
    if running:
        worker.start(1, [0.0, 1.0], [[0.0] * 6, [0.1] * 6], [[0.0] * 6, [0.0] * 6])
    worker.stop("operator", state)
    stops = [c for c in worker.control.calls if c != "servoJ"]
    assert stops == ([expected] if expected else [])
    assert worker.run is None
    ours.close()
