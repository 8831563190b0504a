"""The ``sim`` driver: a kinematic UR5e + 2F-85 in the twin's cell.

The arm follows commanded trajectories at the control rate (500 Hz, like the UR's RTDE loop):
each 2 ms cycle it moves towards the trajectory's reference, with velocity, acceleration and
position clamped to the UR5e's limits (a trajectory that would need more is refused before it
starts). The gripper moves its fingers at the commanded speed; closing on an object stops the
fingers at the object's width, centres it between them (the 2F-85's fingers are coupled) and
attaches it to the TCP; opening lets it fall onto the surface below (:meth:`CellWorld.release`).

Time: :meth:`SimDriver.advance` integrates a given span of simulated time (tests, offline
export); :meth:`SimDriver.run` keeps simulated time on the wall clock.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field

import numpy as np

from telepick.messages import JointState, RobotMode, SafetyStatus, Trajectory
from telepick.messages.robot_sim import ExecuteProgress, ExecuteState, GripperCommand, GripperState

from .driver import RobotDriver, StateCallback, follow_motion
from .kinematics import GRIPPER_MAX_WIDTH_M, JOINT_NAMES, JointLimits, RobotModel
from .trajectory import JointSpline, TrajectoryRejected, check_limits
from .world import CellWorld

__all__ = ["GraspRegion", "SimDriver"]

log = logging.getLogger("telepick.robot")

STALL_LOG_PERIOD_S = 30.0


@dataclass(frozen=True)
class GraspRegion:
    """The space swept by the 2F-85's finger pads, in the TCP frame (x = closing axis)."""

    half_height_m: float = 0.018  # along z (approach)
    half_depth_m: float = 0.011  # along y (the pads are 22 mm wide)
    min_points: int = 5  # surface samples between the pads needed for a contact


@dataclass(eq=False)
class _Motion:
    spline: JointSpline
    start_s: float
    done: asyncio.Event = field(default_factory=asyncio.Event)
    outcome: ExecuteState = ExecuteState.RUNNING
    message: str = ""


@dataclass(eq=False)
class _GripperMotion:
    target_m: float
    speed_m_s: float
    force_n: float
    contact_m: float | None  # width at which the fingers meet an object
    body: str | None
    shift_in_tcp_m: float  # how far the object slides along x to sit centred
    done: asyncio.Event = field(default_factory=asyncio.Event)
    message: str = ""


class SimDriver(RobotDriver):
    """A kinematic UR5e with a Robotiq 2F-85 in a :class:`CellWorld`."""

    def __init__(
        self,
        *,
        model: RobotModel,
        world: CellWorld,
        limits: JointLimits,
        initial_positions_rad: np.ndarray,
        control_rate_hz: float = 500.0,
        state_rate_hz: float = 250.0,
        progress_rate_hz: float = 10.0,
        start_tolerance_rad: float = 0.01,
        grasp_region: GraspRegion | None = None,
        clock: Callable[[], float] = time.monotonic,
        epoch_nanos: int | None = None,
    ) -> None:
        self.joint_names = list(JOINT_NAMES)
        self.model = model
        self.world = world
        self.limits = limits
        self.dt = 1.0 / control_rate_hz
        self.state_rate_hz = state_rate_hz
        self.progress_period_s = 1.0 / progress_rate_hz
        self.start_tolerance_rad = start_tolerance_rad
        self.grasp_region = grasp_region or GraspRegion()
        self.q = np.array(initial_positions_rad, dtype=float)
        if self.q.shape != (6,):
            raise ValueError("initial_positions_rad needs six values")
        self.qd = np.zeros(6)
        self.time_s = 0.0  # simulated time since start
        self.gripper_width_m = GRIPPER_MAX_WIDTH_M
        self._clock = clock
        self._epoch_nanos = time.time_ns() if epoch_nanos is None else epoch_nanos
        self._wall_start: float | None = None
        self._stalls = 0
        self._stall_logged_at = -STALL_LOG_PERIOD_S
        self._motion: _Motion | None = None
        self._gripper: _GripperMotion | None = None
        self.cycles = 0
        self._held_width = 0.0
        self.world.update_held(self.world_from_tcp())

    # -- kinematics helpers ----------------------------------------------------------------
    def base_from_tcp(self) -> np.ndarray:
        return self.model.base_from_tcp(self.q)

    def world_from_tcp(self) -> np.ndarray:
        return self.world.world_from_base @ self.base_from_tcp()

    def stamp_nanos(self) -> int:
        """The current simulated time as ns since the epoch."""
        return self._epoch_nanos + int(round(self.time_s * 1e9))

    # -- state -----------------------------------------------------------------------------
    def state(self) -> JointState:
        moving = self._motion is not None or bool(np.any(self.qd != 0))
        return JointState(
            stamp_nanos=self.stamp_nanos(),
            frame_id="base_link",
            joint_names=self.joint_names,
            positions_rad=self.q.copy(),
            velocities_rad_s=self.qd.copy(),
            base_from_tcp=self.base_from_tcp(),
            robot_mode=RobotMode.MOVING if moving else RobotMode.RUNNING,
            safety_status=SafetyStatus.NORMAL,
            gripper_width_m=float(self.gripper_width_m),
            gripper_holding=self.world.holding,
        )

    @property
    def busy(self) -> bool:
        return self._motion is not None

    # -- trajectories ----------------------------------------------------------------------
    def _spline(self, trajectory: Trajectory) -> JointSpline:
        names = list(trajectory.joint_names)
        if sorted(names) != sorted(self.joint_names):
            raise TrajectoryRejected(f"trajectory joints {names} are not the UR5e's {self.joint_names}")
        order = [names.index(n) for n in self.joint_names]
        positions = np.asarray(trajectory.positions_rad, dtype=float)[:, order]
        times = np.asarray(trajectory.times_from_start_s, dtype=float)
        velocities = None
        if trajectory.velocities_rad_s is not None:
            velocities = np.asarray(trajectory.velocities_rad_s, dtype=float)[:, order]
        if times[0] > 0:  # the motion starts from where the arm is, at rest
            positions = np.vstack([self.q, positions])
            times = np.r_[0.0, times]
            if velocities is not None:
                velocities = np.vstack([np.zeros(6), velocities])
        else:
            gap = np.abs(positions[0] - self.q)
            if gap.max() > self.start_tolerance_rad:
                j = int(gap.argmax())
                raise TrajectoryRejected(
                    f"trajectory starts {gap[j]:.4f} rad from the arm's position at {self.joint_names[j]} "
                    f"(tolerance {self.start_tolerance_rad} rad); start at the current position or at t > 0"
                )
            positions = positions.copy()
            positions[0] = self.q
        if velocities is not None and (np.abs(velocities[0]).max() > 1e-6 or np.abs(velocities[-1]).max() > 1e-6):
            raise TrajectoryRejected("trajectory must start and end at rest (zero velocity)")
        spline = JointSpline.through(times, positions, velocities)
        check_limits(spline, self.limits, self.joint_names, rate_hz=1.0 / self.dt)
        return spline

    def validate(self, trajectory: Trajectory) -> None:
        self._spline(trajectory)

    def start(self, trajectory: Trajectory) -> _Motion:
        """Accept a trajectory and start following it at the next control cycle."""
        if self._motion is not None:
            raise TrajectoryRejected("the arm is executing another trajectory; stop it first")
        self.sync()
        motion = _Motion(self._spline(trajectory), self.time_s)
        self._motion = motion
        return motion

    def _progress(self, motion: _Motion, state: ExecuteState, message: str = "") -> ExecuteProgress:
        elapsed = min(max(self.time_s - motion.start_s, 0.0), motion.spline.duration_s)
        duration = motion.spline.duration_s
        return ExecuteProgress(
            stamp_nanos=self.stamp_nanos(),
            state=state,
            fraction=1.0 if duration == 0 else min(elapsed / duration, 1.0),
            time_from_start_s=elapsed,
            duration_s=duration,
            positions_rad=self.q.copy(),
            message=message,
        )

    async def execute(self, trajectory: Trajectory) -> AsyncIterator[ExecuteProgress]:
        motion = self.start(trajectory)
        async for progress in follow_motion(motion, self._progress, self.progress_period_s):
            yield progress

    def stop(self, reason: str = "") -> None:
        self.sync()
        self.qd[:] = 0.0
        if self._motion is not None:
            self._finish(ExecuteState.STOPPED, f"stopped: {reason}" if reason else "stopped")
        if self._gripper is not None:
            self._gripper.target_m = self.gripper_width_m
        log.info("arm stopped at t=%.3f s%s", self.time_s, f" ({reason})" if reason else "")

    def _finish(self, outcome: ExecuteState, message: str = "") -> None:
        motion, self._motion = self._motion, None
        if motion is not None:
            motion.outcome, motion.message = outcome, message
            motion.done.set()

    # -- gripper ---------------------------------------------------------------------------
    def _grasp_candidate(self, width_m: float) -> tuple[str, float, float] | None:
        """The object between the open fingers: (name, its width across the pads, centring shift)."""
        tcp_from_world = np.linalg.inv(self.world_from_tcp())
        region = self.grasp_region
        best = None
        for body in self.world.objects:
            if body.name == self.world.holding:
                continue
            pose = tcp_from_world @ body.world_from_body
            points = body.surface_points @ pose[:3, :3].T + pose[:3, 3]
            inside = (
                (np.abs(points[:, 2]) <= region.half_height_m)
                & (np.abs(points[:, 1]) <= region.half_depth_m)
                & (np.abs(points[:, 0]) <= width_m / 2)
            )
            if inside.sum() < region.min_points:
                continue
            x = points[inside, 0]
            span = float(x.max() - x.min())
            if best is None or span > best[1]:
                best = (body.name, span, -float(x.max() + x.min()) / 2)
        return best

    def start_gripper(self, command: GripperCommand) -> _GripperMotion:
        """Start moving the fingers; contacts are worked out now, while the fingers are apart."""
        self.sync()
        if self._gripper is not None:
            self._gripper.message = "superseded by a new gripper command"
            self._gripper.done.set()
        target = float(np.clip(command.width_m, 0.0, GRIPPER_MAX_WIDTH_M))
        contact, body, shift = None, None, 0.0
        if target < self.gripper_width_m and self.world.holding is None:
            candidate = self._grasp_candidate(self.gripper_width_m)
            if candidate is not None and candidate[1] > target:
                body, contact, shift = candidate
        motion = _GripperMotion(target, command.speed_m_s, command.force_n, contact, body, shift)
        self._gripper = motion
        return motion

    def gripper_state(self, message: str = "") -> GripperState:
        return GripperState(
            stamp_nanos=self.stamp_nanos(),
            frame_id="base_link",
            width_m=float(self.gripper_width_m),
            holding=self.world.holding,
            state=ExecuteState.SUCCEEDED,
            message=message,
        )

    async def gripper(self, command: GripperCommand) -> GripperState:
        motion = self.start_gripper(command)
        await motion.done.wait()
        return self.gripper_state(motion.message)

    def _step_gripper(self, dt: float) -> None:
        g = self._gripper
        if g is None:
            return
        step = g.speed_m_s * dt
        goal = g.target_m if g.contact_m is None else max(g.target_m, g.contact_m)
        if self.world.holding is not None:  # the fingers cannot close through the held object
            goal = max(goal, self._held_width)
        width = self.gripper_width_m
        width = min(width + step, goal) if goal > width else max(width - step, goal)
        self.gripper_width_m = width
        holding = self.world.holding
        if holding is not None and g.target_m > width - 1e-9 and width > self._held_width + 0.002:
            self.world.release()
            g.message = f"released {holding}"
            log.info("released %s", holding)
        if abs(width - goal) < 1e-12:
            if g.contact_m is not None and g.body is not None and self.world.holding is None:
                world_from_tcp = self.world_from_tcp()
                body = self.world.body(g.body)
                shift = np.eye(4)
                shift[0, 3] = g.shift_in_tcp_m
                centred = world_from_tcp @ shift @ np.linalg.inv(world_from_tcp) @ body.world_from_body
                self.world.attach(g.body, world_from_tcp, world_from_body=centred)
                self._held_width = g.contact_m
                g.message = f"holding {g.body} at {g.contact_m * 1000:.1f} mm"
                log.info("grasped %s", g.body)
            g.done.set()
            self._gripper = None

    # -- integration -----------------------------------------------------------------------
    def _cycle(self) -> None:
        """One control cycle: follow the reference within the limits, move the gripper."""
        dt = self.dt
        motion = self._motion
        if motion is not None:
            t_next = self.time_s + dt - motion.start_s
            reference, _, _ = motion.spline.sample(t_next)
            wanted = (reference[0] - self.q) / dt
            limits = self.limits
            velocity = np.clip(wanted, -limits.velocity_rad_s, limits.velocity_rad_s)
            change = np.clip(velocity - self.qd, -limits.acceleration_rad_s2 * dt, limits.acceleration_rad_s2 * dt)
            velocity = self.qd + change
            self.q = np.clip(self.q + velocity * dt, limits.lower_rad, limits.upper_rad)
            self.qd = velocity
            if t_next >= motion.spline.duration_s - 1e-12:
                final = motion.spline.positions[-1]
                if np.abs(final - self.q).max() < 1e-3:
                    self.q = final.copy()
                    self.qd[:] = 0.0
                    self._finish(ExecuteState.SUCCEEDED, "reached the last waypoint")
                elif t_next > motion.spline.duration_s + 1.0:
                    self.qd[:] = 0.0
                    self._finish(ExecuteState.FAILED, "could not reach the last waypoint within the limits")
        else:
            self.qd[:] = 0.0
        self._step_gripper(dt)
        self.time_s += dt
        self.cycles += 1
        if self.world.holding is not None:
            self.world.update_held(self.world_from_tcp())

    def advance(self, duration_s: float) -> None:
        """Integrate ``duration_s`` of simulated time in control cycles."""
        for _ in range(int(round(duration_s / self.dt))):
            self._cycle()

    def sync(self) -> None:
        """Catch simulated time up with the wall clock (only while :meth:`run` drives it)."""
        if self._wall_start is None:
            return
        behind = (self._clock() - self._wall_start) - self.time_s
        if behind > 0.25:  # the loop stalled (e.g. a busy machine): skip ahead, do not race
            self._stalls += 1
            now = self._clock()
            if now - self._stall_logged_at >= STALL_LOG_PERIOD_S:  # a busy machine stalls often: say it now and then
                log.warning(
                    "control loop fell %.0f ms behind (%d stalls since the last report); motion paused, not raced",
                    behind * 1000, self._stalls,
                )  # fmt: skip
                self._stall_logged_at, self._stalls = now, 0
            self._wall_start += behind - self.dt
            behind = self.dt
        for _ in range(int(behind / self.dt)):
            self._cycle()

    async def run(self, on_state: StateCallback) -> None:
        period = 1.0 / self.state_rate_hz
        self._wall_start = self._clock() - self.time_s
        next_tick = self._clock()
        try:
            while True:
                self.sync()
                on_state(self.state())
                next_tick += period
                delay = next_tick - self._clock()
                if delay < -period:  # late by more than a tick: do not burst to catch up
                    next_tick = self._clock()
                await asyncio.sleep(max(delay, 0.0))
        finally:
            self._wall_start = None
