"""The process that owns the ur-rtde interfaces of the ``ur`` driver.

Why a process: ur-rtde's Python bindings hold the GIL while they block (a constructor waiting for
the controller, a reconnect, a command waiting for the script), and some of those waits have no
timeout. In the robot service's own process that would freeze the event loop — no state, no
``robot/stop`` — for as long as the controller takes. Here only this worker waits; the driver
keeps serving, sees the worker's silence, and can kill and respawn it.

The worker runs one loop at the servo rate (500 Hz by default, the e-Series robot rate):

1. handle the driver's commands (connect, disconnect, reupload, trajectory, stop);
2. read the state from RTDEReceiveInterface and send it to the driver every few cycles;
3. while a trajectory runs, sample its spline and stream the setpoint with ``servoJ``
   (``time`` = one servo period, so the controller interpolates between our setpoints).

Trajectories stream through ``servoJ`` rather than ``moveJ`` paths: the planner's timing is
kept exactly (a ``moveJ`` path is re-timed by the controller and needs a script re-upload per
path), every setpoint is the supervised one, and a stop takes effect at the next servo cycle —
the setpoint freezes at once (the arm converges on it), then ``servoStop`` decelerates.
If the state goes stale or the program stops mid-trajectory, the setpoint freezes and the
trajectory ends ``failed`` with the reason; the driver's recovery takes it from there.
"""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from .trajectory import JointSpline

__all__ = ["WorkerConfig", "worker_main"]


@dataclass(frozen=True)
class WorkerConfig:
    """What the worker needs to know (picklable)."""

    host: str
    servo_rate_hz: float = 500.0
    state_every: int = 2  # send the state every N servo cycles (250 Hz at 500 Hz)
    lookahead_s: float = 0.1
    gain: float = 300.0
    stop_deceleration_rad_s2: float = 10.0
    stale_after_s: float = 0.2  # no new controller timestamp for this long = stale
    settle_tolerance_rad: float = 1e-3
    settle_timeout_s: float = 1.0
    rtde_watchdog_hz: float = 0.0  # 0 = off (see URSIM.md)
    frequency_hz: float = -1.0  # RTDE output frequency; -1 = the controller's rate
    remote_control_check: bool = True  # ur-rtde refuses a robot in local mode (PolyScope >= 5.6)


@dataclass
class _Run:
    ident: int
    spline: JointSpline
    start: float
    setpoint: np.ndarray
    settling_since: float | None = None


class _Worker:
    def __init__(self, conn: Connection, config: WorkerConfig) -> None:
        self.conn = conn
        self.config = config
        self.period = 1.0 / config.servo_rate_hz
        self.receive: Any = None
        self.control: Any = None
        self.run: _Run | None = None
        self.last_stamp = -1.0
        self.last_stamp_at = time.monotonic()
        self.cycle = 0
        self.state: dict[str, Any] = {}

    # -- messages to the driver ------------------------------------------------------------
    def send(self, *message: Any) -> None:
        try:
            self.conn.send(message)
        except (BrokenPipeError, OSError):
            raise SystemExit(0) from None  # the driver is gone

    def log(self, level: str, text: str) -> None:
        self.send("log", level, text)

    # -- connection ------------------------------------------------------------------------
    def connect_receive(self) -> None:
        import rtde_receive

        self.disconnect_receive()
        self.receive = rtde_receive.RTDEReceiveInterface(self.config.host, self.config.frequency_hz)
        self.last_stamp, self.last_stamp_at = -1.0, time.monotonic()
        self.send("connected", "receive")

    def connect_control(self) -> None:
        import rtde_control

        self.disconnect_control()
        flags = rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT
        if not self.config.remote_control_check:
            flags |= rtde_control.RTDEControlInterface.FLAG_DISABLE_REMOTE_CONTROL_CHECK
        self.control = rtde_control.RTDEControlInterface(self.config.host, self.config.frequency_hz, int(flags))
        if self.config.rtde_watchdog_hz > 0:
            self.control.setWatchdog(self.config.rtde_watchdog_hz)
        self.send("connected", "control")

    def disconnect_receive(self) -> None:
        if self.receive is not None:
            try:
                self.receive.disconnect()
            except Exception as error:  # a dead socket may refuse a clean close
                self.log("info", f"receive disconnect: {error}")
            self.receive = None

    def disconnect_control(self) -> None:
        if self.control is not None:
            try:
                self.control.disconnect()
            except Exception as error:
                self.log("info", f"control disconnect: {error}")
            self.control = None

    def reupload(self) -> None:
        if self.control is None:
            raise RuntimeError("no control interface to re-upload the script through")
        if not self.control.reuploadScript():
            raise RuntimeError("reuploadScript failed")
        deadline = time.monotonic() + 5.0
        while not self.control.isProgramRunning():
            if time.monotonic() > deadline:
                raise RuntimeError("the control script did not start within 5 s")
            time.sleep(0.01)
        self.send("connected", "script")

    # -- state -----------------------------------------------------------------------------
    def read_state(self, now: float) -> dict[str, Any]:
        r = self.receive
        state: dict[str, Any] = {"t": now, "receive": False, "control": self.control is not None}
        if r is None:
            return state
        try:
            connected = bool(r.isConnected())
            stamp = float(r.getTimestamp())
            state.update(
                receive=connected,
                stamp=stamp,
                q=list(r.getActualQ()),
                qd=list(r.getActualQd()),
                robot_mode=int(r.getRobotMode()),
                safety_mode=int(r.getSafetyMode()),
                status_bits=int(r.getRobotStatus()),
                safety_bits=int(r.getSafetyStatusBits()),
                speed_scaling=float(r.getSpeedScaling()),
                runtime_state=int(r.getRuntimeState()),
            )
        except Exception as error:  # a broken interface reads as disconnected
            state["receive"] = False
            state["error"] = str(error)
            return state
        if stamp != self.last_stamp:
            self.last_stamp, self.last_stamp_at = stamp, now
        state["age_s"] = now - self.last_stamp_at
        state["control"] = self.control is not None and self._control_connected()
        return state

    def _control_connected(self) -> bool:
        try:
            return bool(self.control.isConnected())
        except Exception:
            return False

    def fresh(self, state: dict[str, Any]) -> bool:
        return bool(state.get("receive")) and state.get("age_s", 1e9) <= self.config.stale_after_s and len(state.get("q", [])) == 6

    # -- motion ----------------------------------------------------------------------------
    def start(self, ident: int, times: list[float], positions: list[list[float]], velocities: list[list[float]]) -> None:
        if self.run is not None:
            self.finish("stopped", "superseded by a new trajectory")
        spline = JointSpline.through(np.asarray(times), np.asarray(positions), np.asarray(velocities))
        self.run = _Run(ident, spline, time.monotonic(), spline.positions[0].copy())
        self.send("started", ident)

    def finish(self, outcome: str, message: str) -> None:
        run, self.run = self.run, None
        if run is not None:
            self.send("done", run.ident, outcome, message, time.monotonic() - run.start)

    def freeze(self) -> None:
        """Hold the last setpoint (a realtime command: no wait for the script)."""
        if self.run is not None and self.control is not None:
            try:
                self.control.servoJ(self.run.setpoint.tolist(), 0.0, 0.0, self.period, self.config.lookahead_s, self.config.gain)
            except Exception as error:
                self.log("warning", f"freeze failed: {error}")

    def servo_stop(self) -> None:
        if self.control is None:
            return
        try:
            self.control.servoStop(self.config.stop_deceleration_rad_s2)
        except Exception as error:
            self.log("warning", f"servoStop failed: {error}")

    def stop(self, reason: str, state: dict[str, Any]) -> None:
        was_running = self.run is not None
        self.freeze()
        self.finish("stopped", reason)
        # Only a fresh state that shows the program stopped spares the stop command: a stale
        # one (the receive stream stalled) proves nothing about the arm, which may be moving.
        program_stopped = self.fresh(state) and not state.get("status_bits", 0) & 2
        if self.control is not None and not program_stopped:
            if was_running:
                self.servo_stop()
            else:
                try:
                    self.control.stopJ(self.config.stop_deceleration_rad_s2, True)
                except Exception as error:
                    self.log("warning", f"stopJ failed: {error}")

    def step_motion(self, now: float, state: dict[str, Any]) -> None:
        run = self.run
        if run is None:
            return
        if not self.fresh(state):
            self.freeze()
            self.finish("failed", f"robot state stale for {state.get('age_s', 0):.3f} s (connection lost or stalled)")
            return
        if not state.get("status_bits", 0) & 2 or state.get("safety_mode", 1) not in (1, 2):
            self.finish("failed", f"the controller stopped the program (safety mode {state.get('safety_mode')})")
            return
        elapsed = now - run.start
        reference, _, _ = run.spline.sample(min(elapsed + self.period, run.spline.duration_s))
        run.setpoint = reference[0]
        try:
            ok = self.control.servoJ(run.setpoint.tolist(), 0.0, 0.0, self.period, self.config.lookahead_s, self.config.gain)
        except Exception as error:
            ok, message = False, str(error)
        else:
            message = "servoJ refused"
        if not ok:
            self.finish("failed", message)
            return
        if elapsed >= run.spline.duration_s:
            error = float(np.abs(np.asarray(state["q"]) - run.spline.positions[-1]).max())
            run.settling_since = run.settling_since or now
            if error <= self.config.settle_tolerance_rad:
                self.servo_stop()
                self.finish("succeeded", f"reached the last waypoint (error {error:.2e} rad)")
            elif now - run.settling_since > self.config.settle_timeout_s:
                self.servo_stop()
                self.finish("failed", f"did not settle on the last waypoint (error {error:.4f} rad)")

    # -- the loop --------------------------------------------------------------------------
    def handle(self, message: tuple, state: dict[str, Any]) -> None:
        kind = message[0]
        try:
            if kind == "connect_receive":
                self.connect_receive()
            elif kind == "connect_control":
                self.connect_control()
            elif kind == "disconnect":
                self.finish("failed", "disconnected")
                self.disconnect_control()
                self.disconnect_receive()
                self.send("disconnected")
            elif kind == "reupload":
                self.reupload()
            elif kind == "trajectory":
                self.start(*message[1:])
            elif kind == "stop":
                self.stop(message[1], state)
            elif kind == "quit":
                raise SystemExit(0)
            else:
                self.log("warning", f"unknown worker command {kind!r}")
        except SystemExit:
            raise
        except Exception as error:
            self.send("error", kind, f"{type(error).__name__}: {error}")

    def loop(self) -> None:
        next_tick = time.monotonic()
        state: dict[str, Any] = {}
        while True:
            now = time.monotonic()
            state = self.read_state(now)
            while self.conn.poll():
                message = self.conn.recv()
                self.handle(message, state)
                now = time.monotonic()
                state = self.read_state(now)
            self.step_motion(now, state)
            self.cycle += 1
            if self.cycle % self.config.state_every == 0:
                self.send("state", state)
            next_tick += self.period
            delay = next_tick - time.monotonic()
            if delay < -self.period:
                next_tick = time.monotonic()
            elif delay > 0:
                # Sleep, but wake for a command (a stop) at once.
                self.conn.poll(delay)


def worker_main(conn: Connection, config: WorkerConfig) -> None:
    """Entry point of the worker process."""
    worker = _Worker(conn, config)
    try:
        worker.loop()
    except SystemExit:
        pass
    except BaseException:
        try:
            conn.send(("crashed", traceback.format_exc()))
        except Exception:
            pass
    finally:
        worker.disconnect_control()
        worker.disconnect_receive()
