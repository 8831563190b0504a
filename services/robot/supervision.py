"""Supervision in the robot service, whatever the driver: limits, speed cap, workspace, stop, heartbeat.

:class:`Supervisor` wraps a :class:`~telepick.robot.driver.RobotDriver` and is what the service
talks to. Before a trajectory reaches the driver it checks, on the spline the arm would follow
(sampled at the control rate; the TCP box at ``check_rate_hz``):

- joint positions within the soft limits (default: the UR5e's own);
- joint velocities within ``speed_scaling_cap`` x the velocity limits, accelerations within the
  acceleration limits;
- the TCP (the grasp point) inside the workspace box, in ``base_link``;
- a fresh heartbeat from the commanding client, once heartbeats are armed.

Every refusal raises :class:`~telepick.robot.trajectory.TrajectoryRejected` with the reason (the
service turns it into an error reply on ``robot/execute``) and is logged (forwarded to
``log/robot``). ``stop()`` goes to the driver synchronously, before anything else runs, and
cancels a trajectory that passed its checks but has not started yet: a stop always wins. The
heartbeat watchdog stops the arm when the client's heartbeats stop while a trajectory runs.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass

import numpy as np

from telepick.messages import JointState, Trajectory
from telepick.messages.robot_sim import ExecuteProgress, GripperCommand, GripperState

from .config import SupervisionSettings
from .driver import RobotDriver, StateCallback
from .kinematics import JointLimits, RobotModel
from .trajectory import JointSpline, TrajectoryRejected

__all__ = ["Supervisor", "WorkspaceBox"]

log = logging.getLogger("telepick.robot")


@dataclass(frozen=True)
class WorkspaceBox:
    """An axis-aligned box for the TCP, in ``base_link``."""

    lower_m: np.ndarray
    upper_m: np.ndarray

    def outside(self, points: np.ndarray) -> np.ndarray:
        """Mask of the points (N x 3) outside the box."""
        return np.any((points < self.lower_m) | (points > self.upper_m), axis=1)


class Supervisor(RobotDriver):
    """The checks every command passes, around any driver."""

    def __init__(
        self,
        driver: RobotDriver,
        *,
        settings: SupervisionSettings,
        limits: JointLimits,
        model: RobotModel | None = None,
        control_rate_hz: float = 500.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.driver = driver
        self.joint_names = list(driver.joint_names)
        self.settings = settings
        self.model = model
        self.control_rate_hz = control_rate_hz
        lower = np.asarray(settings.position_lower_rad, dtype=float) if settings.position_lower_rad else limits.lower_rad
        upper = np.asarray(settings.position_upper_rad, dtype=float) if settings.position_upper_rad else limits.upper_rad
        self.lower, self.upper = np.maximum(lower, limits.lower_rad), np.minimum(upper, limits.upper_rad)
        self.max_velocity = limits.velocity_rad_s * settings.speed_scaling_cap
        self.max_acceleration = limits.acceleration_rad_s2
        self.box = None
        if settings.workspace_min_m is not None and settings.workspace_max_m is not None:
            self.box = WorkspaceBox(np.asarray(settings.workspace_min_m, float), np.asarray(settings.workspace_max_m, float))
        self._clock = clock
        self._last_beat: float | None = None
        self._beat_source = ""
        self._stops = 0  # bumped by every stop: a trajectory checked before a stop never starts
        self._running = 0
        self.refusals: list[str] = []

    # -- heartbeat -----------------------------------------------------------------------------
    def beat(self, source: str = "") -> None:
        """The commanding client is alive."""
        if self._last_beat is None and self.settings.heartbeat != "off":
            log.info("heartbeat watchdog armed by %s", source or "a client")
        self._last_beat = self._clock()
        self._beat_source = source

    @property
    def heartbeat_armed(self) -> bool:
        mode = self.settings.heartbeat
        return mode == "required" or (mode == "auto" and self._last_beat is not None)

    def heartbeat_fresh(self) -> bool:
        return self._last_beat is not None and self._clock() - self._last_beat <= self.settings.heartbeat_timeout_s

    # -- checks --------------------------------------------------------------------------------
    def _refuse(self, reason: str) -> TrajectoryRejected:
        self.refusals.append(reason)
        log.warning("refused: %s", reason)
        return TrajectoryRejected(reason)

    def check(self, trajectory: Trajectory) -> None:
        """Raise :class:`TrajectoryRejected` (and log why) if the trajectory breaks a limit."""
        if self.heartbeat_armed and not self.heartbeat_fresh():
            raise self._refuse(f"no heartbeat from the commanding client within {self.settings.heartbeat_timeout_s} s")
        names = list(trajectory.joint_names)
        if sorted(names) != sorted(self.joint_names):
            raise self._refuse(f"trajectory joints {names} are not the arm's {self.joint_names}")
        order = [names.index(n) for n in self.joint_names]
        positions = np.asarray(trajectory.positions_rad, dtype=float)[:, order]
        times = np.asarray(trajectory.times_from_start_s, dtype=float)
        if not np.all(np.isfinite(positions)) or not np.all(np.isfinite(times)):
            raise self._refuse("trajectory has non-finite positions or times")
        if len(times) > 1 and np.any(np.diff(times) <= 0):
            raise self._refuse("trajectory times must increase strictly")
        velocities = None
        if trajectory.velocities_rad_s is not None:
            velocities = np.asarray(trajectory.velocities_rad_s, dtype=float)[:, order]
        if times[0] > 0:
            q_now = np.asarray(self.driver.state().positions_rad, dtype=float)
            positions, times = np.vstack([q_now, positions]), np.r_[0.0, times]
            if velocities is not None:
                velocities = np.vstack([np.zeros(len(order)), velocities])
        spline = JointSpline.through(times, positions, velocities)
        count = max(int(np.ceil(spline.duration_s * self.control_rate_hz)) + 1, 2)
        t = np.union1d(np.linspace(0.0, spline.duration_s, count), np.clip(spline.times + 1e-9, 0, spline.duration_s))
        pos, vel, acc = spline.sample(t)
        for what, values, low, high, unit in (
            ("position", pos, self.lower, self.upper, "rad"),
            ("velocity", vel, -self.max_velocity, self.max_velocity, "rad/s"),
            ("acceleration", acc, -self.max_acceleration, self.max_acceleration, "rad/s^2"),
        ):
            margin = 1e-3 * np.maximum(np.abs(low), np.abs(high))
            bad = (values < low - margin) | (values > high + margin)
            if bad.any():
                row, joint = np.argwhere(bad)[0]
                value = values[row, joint]
                limit = high[joint] if value > high[joint] else low[joint]
                cap = f" (speed scaling cap {self.settings.speed_scaling_cap:g})" if what == "velocity" and self.settings.speed_scaling_cap < 1 else ""
                raise self._refuse(
                    f"trajectory exceeds the {what} limit of {self.joint_names[joint]}: {value:.4g} {unit} "
                    f"at t={t[row]:.3f} s (limit {limit:.4g} {unit}){cap}"
                )
        if self.box is not None and self.model is not None:
            samples = max(int(np.ceil(spline.duration_s * self.settings.check_rate_hz)) + 1, 2)
            ts = np.union1d(np.linspace(0.0, spline.duration_s, samples), spline.times)
            qs, _, _ = spline.sample(ts)
            tcp = np.array([self.model.base_from_tcp(q)[:3, 3] for q in qs])
            outside = self.box.outside(tcp)
            if outside.any():
                i = int(np.argmax(outside))
                raise self._refuse(
                    f"the TCP leaves the workspace box at t={ts[i]:.3f} s: {np.round(tcp[i], 3).tolist()} m "
                    f"(box {self.box.lower_m.tolist()} .. {self.box.upper_m.tolist()} m in base_link)"
                )

    # -- the driver interface ------------------------------------------------------------------
    def state(self) -> JointState:
        return self.driver.state()

    def validate(self, trajectory: Trajectory) -> None:
        self.check(trajectory)
        self.driver.validate(trajectory)

    async def execute(self, trajectory: Trajectory) -> AsyncIterator[ExecuteProgress]:
        stops = self._stops
        self.check(trajectory)
        if self._stops != stops:
            raise self._refuse("a stop arrived while the trajectory was being checked")
        self._running += 1
        try:
            async for progress in self.driver.execute(trajectory):
                yield progress
        finally:
            self._running -= 1

    def stop(self, reason: str = "") -> None:
        self._stops += 1
        self.driver.stop(reason)

    async def gripper(self, command: GripperCommand) -> GripperState:
        return await self.driver.gripper(command)

    async def _watchdog(self) -> None:
        period = min(self.settings.heartbeat_timeout_s / 5, 0.02)
        while True:
            await asyncio.sleep(period)
            if self._running and self.heartbeat_armed and not self.heartbeat_fresh():
                silence = "never" if self._last_beat is None else f"{self._clock() - self._last_beat:.2f} s ago"
                reason = f"heartbeat lost (last from {self._beat_source or 'the client'} {silence})"
                log.warning("watchdog: %s; stopping the arm", reason)
                self.refusals.append(reason)
                self.stop(reason)
                while self._running:  # one stop per loss
                    await asyncio.sleep(period)

    async def run(self, on_state: StateCallback) -> None:
        watchdog = asyncio.create_task(self._watchdog())
        try:
            await self.driver.run(on_state)
        finally:
            watchdog.cancel()

    def __getattr__(self, name: str):  # the wrapped driver's extras (world, stamp_nanos, ...)
        return getattr(self.driver, name)

