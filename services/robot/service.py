"""The robot service: wiring of a :class:`RobotDriver` to the bus.

| key | model | direction | rate |
|---|---|---|---|
| ``robot/state`` | JointState | out | ``state_rate_hz`` (250 Hz) |
| ``sim/world`` | World | out (sim driver) | ``world_rate_hz`` (10 Hz) and on every change |
| ``robot/execute`` | Trajectory -> ExecuteProgress... | queryable | progress at ``progress_rate_hz`` |
| ``robot/stop`` | StopCommand | in | |
| ``robot/gripper`` | GripperCommand (-> GripperState if queried) | in + queryable | |
| ``robot/heartbeat`` | Health (the commanding client's) | in | >= 1 / ``heartbeat_timeout_s`` |

Every command passes the :class:`~telepick.robot.supervision.Supervisor` first (limits, speed
cap, workspace box, heartbeat); ``robot/stop`` reaches the driver before anything else runs.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator

import numpy as np

from telepick import keys
from telepick.bus import Bus, Request
from telepick.errors import ConfigError
from telepick.messages import Health, JointState, Trajectory
from telepick.messages.robot_sim import ExecuteProgress, GripperCommand, GripperState, StopCommand

from .config import RobotSettings
from .driver import RobotDriver
from .kinematics import JointLimits, RobotModel, ur5e_limits
from .sim import SimDriver
from .supervision import Supervisor
from .world import CellLayout, build_world

__all__ = ["Settings", "create_driver", "run"]

Settings = RobotSettings

log = logging.getLogger("telepick.robot")


def joint_limits(settings: RobotSettings) -> JointLimits:
    """The UR5e's limits with the configured acceleration and velocity share."""
    limits = ur5e_limits(acceleration_rad_s2=settings.limits.acceleration_rad_s2)
    return type(limits)(
        limits.lower_rad,
        limits.upper_rad,
        limits.velocity_rad_s * settings.limits.velocity_fraction,
        limits.acceleration_rad_s2,
    )


def create_driver(settings: RobotSettings, *, epoch_nanos: int | None = None) -> RobotDriver:
    """The driver ``settings.driver`` names, built from the settings."""
    if settings.driver == "ur":
        try:
            import rtde_control  # noqa: F401  (fail early, with a clear message)
        except ImportError as error:
            raise ConfigError("the 'ur' driver needs ur-rtde: pip install 'telepick[robot]'") from error
        from .ur import URDriver

        return URDriver(
            settings=settings.ur,
            model=RobotModel(tcp_offset_m=settings.tcp_offset_m),
            limits=joint_limits(settings),
            state_rate_hz=settings.state_rate_hz,
            progress_rate_hz=settings.progress_rate_hz,
        )
    if settings.driver != "sim":
        raise ConfigError(f"unknown robot driver {settings.driver!r} (sim or ur)")
    world_settings = settings.sim.world
    world = build_world(
        seed=world_settings.seed,
        object_count=world_settings.object_count,
        object_names=world_settings.object_names,
        layout=CellLayout(table_height_m=world_settings.table_height_m),
    )
    limits = joint_limits(settings)
    return SimDriver(
        model=RobotModel(tcp_offset_m=settings.tcp_offset_m),
        world=world,
        limits=limits,
        initial_positions_rad=np.array(settings.sim.initial_positions_rad),
        control_rate_hz=settings.sim.control_rate_hz,
        state_rate_hz=settings.state_rate_hz,
        progress_rate_hz=settings.progress_rate_hz,
        start_tolerance_rad=settings.sim.start_tolerance_rad,
        epoch_nanos=epoch_nanos,
    )


async def run(settings: Settings, bus: Bus, *, driver: RobotDriver | None = None) -> None:
    """Serve the robot until cancelled (``driver`` replaces the configured one, for tests).

    The driver is wrapped in a :class:`Supervisor` unless it is one already.
    """
    cell = settings.bus.cell
    inner = driver or create_driver(settings)
    if isinstance(inner, Supervisor):
        driver, inner = inner, inner.driver
    else:
        model = getattr(inner, "model", None) or RobotModel(tcp_offset_m=settings.tcp_offset_m)
        rate = settings.ur.servo_rate_hz if settings.driver == "ur" else settings.sim.control_rate_hz
        driver = Supervisor(inner, settings=settings.supervision, limits=joint_limits(settings), model=model, control_rate_hz=rate)
    sim = inner if isinstance(inner, SimDriver) else None
    state_key, world_key = keys.robot_state(cell), keys.sim_world(cell)
    published_version = [-1]

    def publish_world(sim: SimDriver) -> None:
        bus.publish(world_key, sim.world.to_message(sim.stamp_nanos()))
        published_version[0] = sim.world.version

    def on_state(state: JointState) -> None:
        bus.publish(state_key, state)
        if sim is not None and sim.world.version != published_version[0]:
            publish_world(sim)  # a grasp or a release: tell the renderer at once

    async def world_loop() -> None:
        if sim is None:
            return
        period = 1.0 / settings.world_rate_hz
        while True:
            publish_world(sim)
            await asyncio.sleep(period)

    async def execute(request: Request) -> AsyncIterator[ExecuteProgress]:
        trajectory = request.decode(Trajectory)  # DecodeError -> a clean error reply
        log.info("executing a trajectory of %d waypoints", len(trajectory.times_from_start_s))
        async for progress in driver.execute(trajectory):
            yield progress

    async def gripper_query(request: Request) -> GripperState:
        return await driver.gripper(request.decode(GripperCommand))

    async def stop_loop() -> None:
        async for command in bus.subscribe(keys.robot_stop(cell), StopCommand):
            try:
                driver.stop(command.reason)
            except Exception:
                log.exception("stop failed")

    async def heartbeat_loop() -> None:
        async for beat in bus.subscribe(keys.robot_heartbeat(cell), Health):
            driver.beat(beat.service)

    tasks: set[asyncio.Task] = set()

    async def gripper_loop() -> None:
        async for command in bus.subscribe(keys.robot_gripper(cell), GripperCommand):
            task = asyncio.create_task(driver.gripper(command))
            tasks.add(task)
            task.add_done_callback(_log_failure)
            task.add_done_callback(tasks.discard)

    tokens = [bus.serve(keys.robot_execute(cell), execute), bus.serve(keys.robot_gripper(cell), gripper_query)]
    log.info("robot service up: driver %s, state at %.0f Hz", settings.driver, settings.state_rate_hz)
    started = time.monotonic()
    try:
        async with asyncio.TaskGroup() as group:
            group.create_task(driver.run(on_state))
            group.create_task(world_loop())
            group.create_task(stop_loop())
            group.create_task(gripper_loop())
            group.create_task(heartbeat_loop())
    finally:
        for token in tokens:
            with contextlib.suppress(Exception):
                token.undeclare()
        for task in tasks:
            task.cancel()
        log.info("robot service down after %.1f s", time.monotonic() - started)


def _log_failure(task: asyncio.Task) -> None:
    if not task.cancelled() and task.exception() is not None:
        log.error("gripper command failed: %s", task.exception())
