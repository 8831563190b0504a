"""The ``ur`` driver: a UR5e (or URSim, or ``telepick emulate-ur``) through ur-rtde, with recovery.

- State: RTDEReceiveInterface at the controller's rate (500 Hz on e-Series), read in the
  :mod:`~telepick.robot.ur_worker` process and published as JointState at ``state_rate_hz``,
  with the robot mode and safety mode mapped to telepick's enums.
- Trajectories: streamed with ``servoJ`` at the servo rate by the worker (why servoJ and why a
  worker process: see :mod:`telepick.robot.ur_worker`).
- Stop: the worker freezes the setpoint at its next cycle, then ``servoStop`` decelerates.
- Gripper: the Robotiq 2F-85 through its URCap socket (:mod:`telepick.robot.gripper_socket`).
- Recovery: a supervisor task diagnoses the controller every 20 ms (:func:`~telepick.robot.
  recovery.diagnose`) and, after a protective stop, an emergency stop, a power loss, a stopped
  program, stalled data, a lost connection or a dead worker, stops what was running and runs the
  fix (:func:`~telepick.robot.recovery.plan`) through the dashboard server and the worker,
  logging every step. While it recovers, trajectories are refused with the reason.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import multiprocessing
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from telepick.messages import JointState, RobotMode, SafetyStatus, Trajectory
from telepick.messages.robot_sim import ExecuteProgress, ExecuteState, GripperCommand, GripperState

from .config import URSettings
from .driver import RobotDriver, StateCallback, follow_motion
from .gripper_socket import GripperError, RobotiqSocketGripper
from .kinematics import GRIPPER_MAX_WIDTH_M, JOINT_NAMES, JointLimits, RobotModel
from .recovery import ControllerView, Fault, Step, diagnose, plan
from .trajectory import JointSpline, TrajectoryRejected, check_limits
from .ur_dashboard import DashboardClient, DashboardError
from .ur_protocol import RobotModeCode, SafetyModeCode
from .ur_worker import WorkerConfig, worker_main

__all__ = ["URDriver", "prepare_spline"]

log = logging.getLogger("telepick.robot")


class _StepFailed(Exception):
    """A recovery step did not succeed (it is retried after a pause)."""


class _Rediagnose(Exception):
    """A step found the controller in another state: diagnose again at once."""


def prepare_spline(
    trajectory: Trajectory,
    joint_names: list[str],
    q_now: np.ndarray,
    limits: JointLimits,
    *,
    start_tolerance_rad: float,
    rate_hz: float,
) -> JointSpline:
    """The spline the arm will follow: reordered joints, started from ``q_now``, within limits.

    Same rules as the ``sim`` driver: a first waypoint at t > 0 means "start from where the arm
    is"; at t = 0 it must lie within ``start_tolerance_rad`` of the arm; start and end at rest.
    """
    names = list(trajectory.joint_names)
    if sorted(names) != sorted(joint_names):
        raise TrajectoryRejected(f"trajectory joints {names} are not the UR5e's {joint_names}")
    order = [names.index(n) for n in joint_names]
    positions = np.asarray(trajectory.positions_rad, dtype=float)[:, order]
    times = np.asarray(trajectory.times_from_start_s, dtype=float)
    velocities = None
    if trajectory.velocities_rad_s is not None:
        velocities = np.asarray(trajectory.velocities_rad_s, dtype=float)[:, order]
    if times[0] > 0:
        positions = np.vstack([q_now, positions])
        times = np.r_[0.0, times]
        if velocities is not None:
            velocities = np.vstack([np.zeros(len(joint_names)), velocities])
    else:
        gap = np.abs(positions[0] - q_now)
        if gap.max() > start_tolerance_rad:
            j = int(gap.argmax())
            raise TrajectoryRejected(
                f"trajectory starts {gap[j]:.4f} rad from the arm's position at {joint_names[j]} "
                f"(tolerance {start_tolerance_rad} rad); start at the current position or at t > 0"
            )
        positions = positions.copy()
        positions[0] = q_now
    if velocities is not None and (np.abs(velocities[0]).max() > 1e-6 or np.abs(velocities[-1]).max() > 1e-6):
        raise TrajectoryRejected("trajectory must start and end at rest (zero velocity)")
    spline = JointSpline.through(times, positions, velocities)
    check_limits(spline, limits, joint_names, rate_hz=rate_hz)
    return spline


@dataclass(eq=False)
class _Motion:
    ident: int
    duration_s: float
    started: float = field(default_factory=time.monotonic)
    done: asyncio.Event = field(default_factory=asyncio.Event)
    outcome: ExecuteState = ExecuteState.RUNNING
    message: str = ""


class URDriver(RobotDriver):
    """A UR5e with a Robotiq 2F-85 behind a UR controller (real, URSim or emulated)."""

    def __init__(
        self,
        *,
        settings: URSettings,
        model: RobotModel,
        limits: JointLimits,
        state_rate_hz: float = 250.0,
        progress_rate_hz: float = 10.0,
    ) -> None:
        self.joint_names = list(JOINT_NAMES)
        self.settings = settings
        self.model = model
        self.limits = limits
        self.state_rate_hz = state_rate_hz
        self.progress_period_s = 1.0 / progress_rate_hz
        self.dashboard = DashboardClient(settings.host, settings.dashboard_port, timeout_s=settings.command_timeout_s)
        self.gripper_client = RobotiqSocketGripper(settings.host, settings.gripper_port, timeout_s=settings.command_timeout_s)
        self.fault: Fault | None = Fault.CONNECTION_LOST  # nothing is connected yet
        self.step: Step | None = None
        self.recovery_log: list[str] = []  # every step, for tests and the console
        self.recoveries = 0
        self.gripper_width_m = GRIPPER_MAX_WIDTH_M
        self.gripper_holding: str | None = None
        self._state: dict[str, Any] = {}
        self._q = np.zeros(6)
        self._has_state = False
        self._stamp_nanos = 0
        self._process: Any = None
        self._conn: Any = None
        self._replies: dict[str, asyncio.Future] = {}
        self._motion: _Motion | None = None
        self._ids = itertools.count(1)
        self._loop: asyncio.AbstractEventLoop | None = None

    # -- the worker process ------------------------------------------------------------------
    def _worker_config(self) -> WorkerConfig:
        s = self.settings
        return WorkerConfig(
            host=s.host,
            servo_rate_hz=s.servo_rate_hz,
            state_every=max(1, round(s.servo_rate_hz / self.state_rate_hz)),
            lookahead_s=s.servo_lookahead_s,
            gain=s.servo_gain,
            stop_deceleration_rad_s2=s.stop_deceleration_rad_s2,
            stale_after_s=s.stale_after_s,
            settle_tolerance_rad=s.settle_tolerance_rad,
            rtde_watchdog_hz=s.rtde_watchdog_hz,
            remote_control_check=s.remote_control_check,
        )

    def _start_worker(self) -> None:
        context = multiprocessing.get_context("spawn")
        parent, child = context.Pipe()
        process = context.Process(target=worker_main, args=(child, self._worker_config()), name="ur-rtde-worker", daemon=True)
        process.start()
        child.close()
        self._process, self._conn = process, parent
        assert self._loop is not None
        self._loop.add_reader(parent.fileno(), self._on_worker_readable)
        self._state = {}

    def _stop_worker(self) -> None:
        conn, process = self._conn, self._process
        self._conn = self._process = None
        if conn is not None:
            with contextlib.suppress(Exception):
                assert self._loop is not None
                self._loop.remove_reader(conn.fileno())
            with contextlib.suppress(Exception):
                conn.send(("quit",))
            conn.close()
        if process is not None:
            process.join(1.0)
            if process.is_alive():
                process.kill()
                process.join(1.0)
        for future in self._replies.values():
            if not future.done():
                future.set_exception(_StepFailed("the worker stopped"))
        self._replies.clear()
        self._state = {}

    def _worker_alive(self) -> bool:
        return self._process is not None and self._process.is_alive()

    def _send(self, *message: Any) -> bool:
        if self._conn is None:
            return False
        try:
            self._conn.send(message)
            return True
        except (BrokenPipeError, OSError):
            return False

    def _on_worker_readable(self) -> None:
        conn = self._conn
        try:
            while conn is not None and conn.poll():
                self._dispatch(conn.recv())
        except (EOFError, OSError):
            if self._loop is not None and conn is not None:
                with contextlib.suppress(Exception):
                    self._loop.remove_reader(conn.fileno())
            self._state = {}

    def _dispatch(self, message: tuple) -> None:
        kind = message[0]
        if kind == "state":
            self._state = message[1]
            # Wall-clock stamp of the reading, once, never going back (CLOCK_MONOTONIC is shared).
            reading = time.time_ns() - int(max(time.monotonic() - message[1]["t"], 0.0) * 1e9)
            self._stamp_nanos = max(reading, self._stamp_nanos)
            q = message[1].get("q")
            if q is not None and len(q) == 6:
                self._q = np.asarray(q, dtype=float)
                self._has_state = True
        elif kind in ("connected", "disconnected", "error"):
            command = {"receive": "connect_receive", "control": "connect_control", "script": "reupload"}.get(
                message[1] if len(message) > 1 else "", "disconnect"
            ) if kind != "error" else message[1]
            if kind == "error":
                log.warning("RTDE worker: %s failed: %s", message[1], message[2])
            future = self._replies.pop(command, None)
            if future is not None and not future.done():
                if kind == "error":
                    future.set_exception(_StepFailed(message[2]))
                else:
                    future.set_result(True)
        elif kind == "done":
            _, ident, outcome, text, _elapsed = message
            motion = self._motion
            if motion is not None and motion.ident == ident:
                self._finish(ExecuteState(outcome), text)
        elif kind == "log":
            getattr(log, message[1], log.info)("RTDE worker: %s", message[2])
        elif kind == "crashed":
            log.error("RTDE worker crashed:\n%s", message[1])

    async def _call(self, command: str, reply: str, timeout_s: float) -> None:
        """Ask the worker to do something slow and wait for its answer (kill it if it hangs)."""
        assert self._loop is not None
        future = self._loop.create_future()
        self._replies[command] = future
        if not self._send(command):
            self._replies.pop(command, None)
            raise _StepFailed("the worker is not running")
        try:
            await asyncio.wait_for(future, timeout_s)
        except TimeoutError:
            self._replies.pop(command, None)
            log.error("RTDE worker hung in %s for %.0f s; killing it", command, timeout_s)
            self._stop_worker()
            raise _StepFailed(f"{command} timed out") from None

    # -- state ---------------------------------------------------------------------------------
    def _view(self) -> ControllerView:
        s = self._state
        return ControllerView(
            worker_alive=self._worker_alive(),
            receive_connected=bool(s.get("receive")),
            control_connected=bool(s.get("control")),
            age_s=(s.get("age_s", 0.0) + max(time.monotonic() - s["t"], 0.0)) if "t" in s and "stamp" in s else None,
            robot_mode=s.get("robot_mode"),
            safety_mode=s.get("safety_mode"),
            program_running=bool(s.get("status_bits", 0) & 2),
        )

    def _modes(self) -> tuple[RobotMode, SafetyStatus]:
        s = self._state
        safety = {
            SafetyModeCode.NORMAL: SafetyStatus.NORMAL,
            SafetyModeCode.REDUCED: SafetyStatus.REDUCED,
            SafetyModeCode.PROTECTIVE_STOP: SafetyStatus.PROTECTIVE_STOP,
            SafetyModeCode.SAFEGUARD_STOP: SafetyStatus.PROTECTIVE_STOP,
            SafetyModeCode.ROBOT_EMERGENCY_STOP: SafetyStatus.EMERGENCY_STOP,
            SafetyModeCode.SYSTEM_EMERGENCY_STOP: SafetyStatus.EMERGENCY_STOP,
        }.get(s.get("safety_mode"), SafetyStatus.FAULT if "safety_mode" in s else SafetyStatus.NORMAL)
        view = self._view()
        if not view.receive_connected or self.fault in (Fault.CONNECTION_LOST, Fault.WORKER_DIED, Fault.STALLED):
            return RobotMode.DISCONNECTED, safety
        mode = s.get("robot_mode")
        if mode in (RobotModeCode.POWER_OFF, RobotModeCode.POWER_ON, RobotModeCode.BOOTING):
            return RobotMode.POWER_OFF, safety
        if self.fault is not None or safety not in (SafetyStatus.NORMAL, SafetyStatus.REDUCED) or not s.get("status_bits", 0) & 2:
            return RobotMode.FAULT, safety  # also before the supervisor's next look
        if mode == RobotModeCode.IDLE:
            return RobotMode.IDLE, safety
        moving = self._motion is not None or bool(np.any(np.abs(np.asarray(s.get("qd", [0.0]))) > 1e-4))
        return (RobotMode.MOVING if moving else RobotMode.RUNNING), safety

    def state(self) -> JointState:
        mode, safety = self._modes()
        s = self._state
        qd = np.asarray(s.get("qd", np.zeros(6)), dtype=float) if mode is not RobotMode.DISCONNECTED else np.zeros(6)
        return JointState(
            stamp_nanos=self._stamp_nanos or time.time_ns(),
            frame_id="base_link",
            joint_names=self.joint_names,
            positions_rad=self._q.copy(),
            velocities_rad_s=qd if len(qd) == 6 else np.zeros(6),
            base_from_tcp=self.model.base_from_tcp(self._q),
            robot_mode=mode,
            safety_status=safety,
            gripper_width_m=float(self.gripper_width_m),
            gripper_holding=self.gripper_holding,
        )

    # -- trajectories --------------------------------------------------------------------------
    def _ready_or_refuse(self) -> None:
        if self.fault is not None:
            step = f" ({self.step.value})" if self.step is not None else ""
            raise TrajectoryRejected(f"the robot is not ready: recovering from {self.fault.value}{step}")
        if not self._has_state:
            raise TrajectoryRejected("no robot state yet")

    def validate(self, trajectory: Trajectory) -> None:
        prepare_spline(trajectory, self.joint_names, self._q, self.limits,
                       start_tolerance_rad=self.settings.start_tolerance_rad, rate_hz=self.settings.servo_rate_hz)

    async def execute(self, trajectory: Trajectory) -> AsyncIterator[ExecuteProgress]:
        self._ready_or_refuse()
        if self._motion is not None:
            raise TrajectoryRejected("the arm is executing another trajectory; stop it first")
        spline = prepare_spline(trajectory, self.joint_names, self._q, self.limits,
                                start_tolerance_rad=self.settings.start_tolerance_rad, rate_hz=self.settings.servo_rate_hz)
        motion = _Motion(next(self._ids), spline.duration_s)
        self._motion = motion
        if not self._send("trajectory", motion.ident, spline.times.tolist(), spline.positions.tolist(), spline.velocities.tolist()):
            self._motion = None
            raise TrajectoryRejected("the RTDE worker is not running")
        async for progress in follow_motion(motion, self._progress, self.progress_period_s):
            yield progress

    def _progress(self, motion: _Motion, state: ExecuteState, message: str = "") -> ExecuteProgress:
        elapsed = min(max(time.monotonic() - motion.started, 0.0), motion.duration_s)
        return ExecuteProgress(
            stamp_nanos=time.time_ns(),
            state=state,
            fraction=1.0 if motion.duration_s == 0 or state is ExecuteState.SUCCEEDED else min(elapsed / motion.duration_s, 1.0),
            time_from_start_s=elapsed,
            duration_s=motion.duration_s,
            positions_rad=self._q.copy(),
            message=message,
        )

    def _finish(self, outcome: ExecuteState, message: str) -> None:
        motion, self._motion = self._motion, None
        if motion is not None and not motion.done.is_set():
            motion.outcome, motion.message = outcome, message
            motion.done.set()
            log.info("trajectory %d ended %s: %s", motion.ident, outcome.value, message)

    def stop(self, reason: str = "") -> None:
        """Freeze and decelerate at the worker's next cycle; the trajectory ends ``stopped``."""
        text = f"stopped: {reason}" if reason else "stopped"
        sent = self._send("stop", text)
        if not sent or not self._worker_alive():
            self._finish(ExecuteState.STOPPED, text + " (the RTDE worker is not running)")
        elif self._motion is not None and self._loop is not None:
            motion = self._motion
            # If the worker does not confirm promptly, end the trajectory here anyway.
            self._loop.call_later(0.5, lambda: self._finish(ExecuteState.STOPPED, text) if self._motion is motion else None)
        log.info("arm stop requested%s", f" ({reason})" if reason else "")

    # -- gripper -------------------------------------------------------------------------------
    async def gripper(self, command: GripperCommand) -> GripperState:
        try:
            result = await self.gripper_client.move(command.width_m, command.speed_m_s, command.force_n)
        except GripperError as error:
            log.warning("gripper: %s", error)
            return GripperState(stamp_nanos=time.time_ns(), frame_id="base_link", width_m=float(self.gripper_width_m),
                                holding=self.gripper_holding, state=ExecuteState.FAILED, message=str(error))
        self.gripper_width_m = result.width_m
        self.gripper_holding = "object" if result.object_detected else None
        message = f"object detected at {result.width_m * 1000:.1f} mm" if result.object_detected else "at the width"
        return GripperState(stamp_nanos=time.time_ns(), frame_id="base_link", width_m=result.width_m,
                            holding=self.gripper_holding, state=ExecuteState.SUCCEEDED, message=message)

    # -- recovery ------------------------------------------------------------------------------
    def _announce(self, text: str, level: int = logging.WARNING) -> None:
        self.recovery_log.append(text)
        del self.recovery_log[:-500]
        log.log(level, "recovery: %s", text)

    async def _wait_for(self, predicate, what: str, timeout_s: float | None = None) -> None:
        timeout_s = self.settings.step_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                raise _StepFailed(f"timed out after {timeout_s:.1f} s waiting for {what}")
            await asyncio.sleep(0.02)

    async def _do(self, fault: Fault, step: Step) -> None:
        s = self.settings
        view = self._view
        if step is Step.WAIT_LOCKOUT:
            await asyncio.sleep(s.protective_stop_wait_s)
        elif step is Step.UNLOCK:
            deadline = time.monotonic() + s.step_timeout_s
            while True:
                reply = await self.dashboard.command("unlock protective stop")
                if reply.lower().startswith("protective stop releasing"):
                    break
                if time.monotonic() > deadline:
                    raise _StepFailed(f"the controller refuses the unlock: {reply}")
                await asyncio.sleep(0.5)
            await self._wait_for(lambda: view().safety_mode == SafetyModeCode.NORMAL, "safety mode NORMAL")
        elif step is Step.WAIT_RELEASE:
            started = time.monotonic()
            while view().safety_mode in (SafetyModeCode.ROBOT_EMERGENCY_STOP, SafetyModeCode.SYSTEM_EMERGENCY_STOP):
                if time.monotonic() - started > 10.0:
                    self._announce("still waiting for the emergency stop button to be released", logging.INFO)
                    started = time.monotonic()
                await asyncio.sleep(0.05)
        elif step is Step.CLOSE_POPUP:
            await self.dashboard.command("close safety popup")
        elif step is Step.POWER_ON:
            if view().robot_mode in (RobotModeCode.POWER_OFF, RobotModeCode.POWER_ON, RobotModeCode.BOOTING, None):
                reply = await self.dashboard.command("power on")
                if reply.lower().startswith("failed"):
                    raise _StepFailed(reply)
            await self._wait_for(lambda: view().robot_mode in (RobotModeCode.IDLE, RobotModeCode.RUNNING), "robot mode IDLE")
        elif step is Step.BRAKE_RELEASE:
            if view().robot_mode != RobotModeCode.RUNNING:
                await self.dashboard.command("brake release")
            await self._wait_for(lambda: view().robot_mode == RobotModeCode.RUNNING, "robot mode RUNNING")
        elif step is Step.REUPLOAD:
            if view().control_connected:
                try:
                    await self._call("reupload", "script", s.connect_timeout_s)
                except _StepFailed as error:
                    self._announce(f"re-upload failed ({error}); reconnecting the control interface", logging.INFO)
                    await self._call("connect_control", "control", s.connect_timeout_s)
            else:
                await self._call("connect_control", "control", s.connect_timeout_s)
        elif step is Step.WAIT_DATA:
            try:
                await self._wait_for(lambda: (view().age_s or 1e9) <= s.stale_after_s, "fresh data", s.stall_grace_s)
            except _StepFailed:
                self._announce(f"no data for {s.stall_grace_s:.1f} s; {Step.RECONNECT.value}")
                await self._do(fault, Step.RECONNECT)
        elif step is Step.RESTART_WORKER:
            self._stop_worker()
            self._start_worker()
        elif step is Step.RECONNECT:
            # A fresh worker: old ur-rtde objects may be stuck in their own reconnect loops, and
            # tearing them down can block; a new process starts clean and sends every recipe.
            self._stop_worker()
            self._start_worker()
            await self._call("connect_receive", "receive", s.connect_timeout_s)
            await self._wait_for(lambda: (view().age_s or 1e9) <= s.stale_after_s, "the first state")
            v = view()
            if v.robot_mode == RobotModeCode.RUNNING and v.safety_mode in (SafetyModeCode.NORMAL, SafetyModeCode.REDUCED):
                await self._call("connect_control", "control", s.connect_timeout_s)
            else:
                self._announce(f"controller not running (mode {v.robot_mode}, safety {v.safety_mode}); control interface later", logging.INFO)
                raise _Rediagnose
        elif step is Step.VERIFY:
            other_since: list[float] = []

            def ready() -> bool:
                current = diagnose(view(), stale_after_s=s.stale_after_s)
                if current is not None and current is not fault:
                    other_since.append(time.monotonic())
                    if other_since[-1] - other_since[0] > 0.5:  # another fault, and it stays
                        raise _Rediagnose
                else:
                    other_since.clear()
                return current is None

            await self._wait_for(ready, "a ready controller")

    async def _recover(self, fault: Fault) -> None:
        first = self.fault is None
        self.fault = fault
        if first:
            self.recoveries += 1
            view = self._view()
            detail = f" (no new data for {view.age_s:.3f} s)" if fault is Fault.STALLED and view.age_s is not None else ""
            self._announce(f"{fault.value} detected{detail}: safe stop, then automatic recovery")
        self.stop(f"{fault.value}")
        self._finish(ExecuteState.FAILED, f"{fault.value}: the arm was stopped")
        for step in plan(fault):
            self.step = step
            self._announce(f"[{fault.value}] {step.value}", logging.WARNING if step is not Step.VERIFY else logging.INFO)
            try:
                await self._do(fault, step)
            except _Rediagnose:
                return
            except (_StepFailed, DashboardError) as error:
                self._announce(f"[{fault.value}] {step.value} failed: {error}; retrying in {self.settings.retry_s:.1f} s")
                await asyncio.sleep(self.settings.retry_s)
                return  # diagnose again: the fault may have changed
            current = diagnose(self._view(), stale_after_s=self.settings.stale_after_s)
            worse = {Fault.EMERGENCY_STOP, Fault.WORKER_DIED} | ({Fault.PROTECTIVE_STOP} if fault is not Fault.EMERGENCY_STOP else set())
            if current is not fault and current in worse:
                self._announce(f"[{fault.value}] the controller now shows {current.value}; switching")
                return
        self.fault, self.step = None, None
        self._announce(f"recovered from {fault.value}: ready", logging.WARNING)

    async def _supervise(self) -> None:
        while True:
            fault = diagnose(self._view(), stale_after_s=self.settings.stale_after_s)
            if fault is None:
                if self.fault is not None:
                    self._announce(f"recovered from {self.fault.value}: ready")
                    self.fault, self.step = None, None
                await asyncio.sleep(0.02)
                continue
            if not self.settings.auto_recover:
                if self.fault is None:
                    self._announce(f"{fault.value} detected: safe stop (automatic recovery is off)")
                    self.stop(fault.value)
                self.fault = fault
                await asyncio.sleep(0.1)
                continue
            await self._recover(fault)

    # -- the control loop ----------------------------------------------------------------------
    async def run(self, on_state: StateCallback) -> None:
        self._loop = asyncio.get_running_loop()
        self._start_worker()
        supervisor = asyncio.create_task(self._supervise())
        period = 1.0 / self.state_rate_hz
        next_tick = time.monotonic()
        try:
            while True:
                if supervisor.done():
                    supervisor.result()  # a bug in the supervisor must not go unnoticed
                if self._has_state:
                    on_state(self.state())
                next_tick += period
                delay = next_tick - time.monotonic()
                if delay < -period:
                    next_tick = time.monotonic()
                await asyncio.sleep(max(delay, 0.0))
        finally:
            supervisor.cancel()
            with contextlib.suppress(BaseException):
                await supervisor
            self._finish(ExecuteState.STOPPED, "the robot service stopped")
            self._send("stop", "the robot service stopped")
            self._stop_worker()
            await self.dashboard.close()
            await self.gripper_client.close()
