"""What the UR controller emulator simulates: the arm's joint motion, ur-rtde's control script,
the Robotiq 2F-85 — all stepped at the controller's 500 Hz cycle, with no network code here.

- :class:`EmulatedArm` integrates joint motion kinematically: ``movej`` with the controller's
  trapezoidal, joint-synchronised profile; ``servoj`` as a linear move to each new target over
  the command's time ``t``; ``speedj`` as an acceleration-limited ramp to a joint velocity;
  ``stopj`` as a deceleration to rest. Velocities are clamped to the UR5e's limits and a joint
  that reaches its position limit causes a protective stop, as on the real arm.
- :class:`ControlScript` recognises ur-rtde's control script (it does not interpret URScript in
  general): each cycle it reads the command register and its argument registers, acts on the
  arm, and answers through the output registers exactly as that script does (ready = 1,
  done = 2, asynchronous progress in output integer register 2). ``movej`` paths that ur-rtde
  injects into the script text are parsed at upload.
- :class:`EmulatedGripper` is the 2F-85 behind the Robotiq URCap's socket protocol (positions
  0..255, speed and force 0..255, object detection against an optional object width).
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field

import numpy as np

from .kinematics import dh_base_from_flange
from .ur_protocol import CMD, CONTROLLER_DONE, CONTROLLER_READY, REALTIME_COMMANDS

__all__ = ["ControlScript", "EmulatedArm", "EmulatedGripper", "PathEntry", "parse_program", "rotation_vector"]

log = logging.getLogger("telepick.robot.emulator")

UR5E_LOWER = np.array([-2 * np.pi, -2 * np.pi, -np.pi, -2 * np.pi, -2 * np.pi, -2 * np.pi])
UR5E_VELOCITY = np.full(6, np.pi)


def rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (the UR pose convention ``[rx, ry, rz]``)."""
    cos = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    if angle < 1e-9:
        return np.zeros(3)
    if np.pi - angle < 1e-6:  # near pi: take the axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(rotation) + 1.0) / 2.0, 0.0))
        signs = np.sign([1.0, rotation[0, 1] + rotation[1, 0], rotation[0, 2] + rotation[2, 0]])
        axis = axis * np.where(signs == 0, 1.0, signs)
        return axis / np.linalg.norm(axis) * angle
    axis = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
    return axis / (2.0 * np.sin(angle)) * angle


def pose_from_matrix(matrix: np.ndarray) -> np.ndarray:
    """``[x, y, z, rx, ry, rz]`` of a 4x4 pose."""
    return np.r_[matrix[:3, 3], rotation_vector(matrix[:3, :3])]


def matrix_from_pose(pose: np.ndarray) -> np.ndarray:
    """4x4 matrix of ``[x, y, z, rx, ry, rz]`` (Rodrigues)."""
    pose = np.asarray(pose, dtype=float)
    matrix = np.eye(4)
    matrix[:3, 3] = pose[:3]
    angle = float(np.linalg.norm(pose[3:]))
    if angle > 1e-12:
        k = pose[3:] / angle
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        matrix[:3, :3] = np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx
    return matrix


# -- the arm ---------------------------------------------------------------------------------
@dataclass
class _Profile:
    """A synchronised trapezoidal joint move (what ``movej`` does)."""

    start: np.ndarray
    goal: np.ndarray
    accel: float
    vel: float
    elapsed: float = 0.0

    def __post_init__(self) -> None:
        distance = float(np.abs(self.goal - self.start).max())
        self.distance = distance
        if distance < 1e-12:
            self.t_acc, self.duration, self.peak = 0.0, 0.0, 0.0
        elif distance < self.vel**2 / self.accel:  # triangular
            self.t_acc = float(np.sqrt(distance / self.accel))
            self.duration = 2 * self.t_acc
            self.peak = self.accel * self.t_acc
        else:
            self.t_acc = self.vel / self.accel
            self.duration = distance / self.vel + self.t_acc
            self.peak = self.vel

    def fraction(self, t: float) -> tuple[float, float]:
        """Share of the way done at ``t`` and its rate (1/s)."""
        if self.duration == 0.0 or t >= self.duration:
            return 1.0, 0.0
        a, ta, d = self.accel, self.t_acc, self.distance
        if t < ta:
            s, v = 0.5 * a * t * t, a * t
        elif t < self.duration - ta:
            s, v = 0.5 * a * ta * ta + self.peak * (t - ta), self.peak
        else:
            rest = self.duration - t
            s, v = d - 0.5 * a * rest * rest, a * rest
        return s / d, v / d


@dataclass
class EmulatedArm:
    """Six joints moved kinematically at the control cycle."""

    q: np.ndarray
    dt: float = 0.002
    lower: np.ndarray = field(default_factory=lambda: UR5E_LOWER.copy())
    upper: np.ndarray = field(default_factory=lambda: -UR5E_LOWER.copy())
    max_velocity: np.ndarray = field(default_factory=lambda: UR5E_VELOCITY.copy())

    def __post_init__(self) -> None:
        self.q = np.asarray(self.q, dtype=float).copy()
        self.qd = np.zeros(6)
        self.qdd = np.zeros(6)
        self.target_q = self.q.copy()
        self.mode = "idle"  # idle | movej | servoj | speedj | stopj
        self.profile: _Profile | None = None
        self.path: list[tuple[np.ndarray, float, float]] = []
        self.servo_from = self.q.copy()
        self.servo_to = self.q.copy()
        self.servo_time = 0.002
        self.servo_elapsed = 0.0
        self.speed_target = np.zeros(6)
        self.speed_accel = 0.5
        self.stop_decel = 10.0
        self.speed_fraction = 1.0  # the speed slider
        self.limit_hit: str | None = None

    # commands
    def movej(self, goal: np.ndarray, accel: float, vel: float) -> None:
        self.path = []
        self._start_profile(goal, accel, vel)

    def _start_profile(self, goal: np.ndarray, accel: float, vel: float) -> None:
        self.profile = _Profile(self.q.copy(), np.asarray(goal, dtype=float).copy(), max(accel, 1e-3), max(vel, 1e-3))
        self.mode = "movej"

    def move_path(self, path: list[tuple[np.ndarray, float, float]]) -> None:
        """Run several ``movej`` targets in turn (blends are not emulated: each one stops)."""
        if not path:
            return
        self.path = list(path[1:])
        self._start_profile(*path[0])

    def servoj(self, target: np.ndarray, time_s: float) -> None:
        if self.mode != "servoj" or not np.array_equal(target, self.servo_to):
            self.servo_from = self.q.copy()
            self.servo_to = np.asarray(target, dtype=float).copy()
            self.servo_elapsed = 0.0
        self.servo_time = max(time_s, self.dt)
        self.mode = "servoj"

    def speedj(self, velocity: np.ndarray, accel: float) -> None:
        self.speed_target = np.asarray(velocity, dtype=float).copy()
        self.speed_accel = max(accel, 1e-3)
        self.mode = "speedj"

    def stopj(self, decel: float) -> None:
        self.path = []
        self.profile = None
        self.stop_decel = max(decel, 1e-3)
        self.mode = "stopj"

    def halt(self) -> None:
        """Stop at once (a safety stop: the brakes of the model are ideal)."""
        self.path = []
        self.profile = None
        self.qd[:] = 0.0
        self.qdd[:] = 0.0
        self.target_q = self.q.copy()
        self.mode = "idle"

    @property
    def move_done(self) -> bool:
        """True when no ``movej``/path/``stopj`` is in progress."""
        return self.mode not in ("movej", "stopj")

    def step(self) -> None:
        """Advance one control cycle."""
        dt = self.dt
        previous_qd = self.qd.copy()
        if self.mode == "movej" and self.profile is not None:
            p = self.profile
            p.elapsed += dt * self.speed_fraction
            s, rate = p.fraction(p.elapsed)
            new_q = p.start + (p.goal - p.start) * s
            self.qd = (p.goal - p.start) * rate * self.speed_fraction
            self.q = new_q
            self.target_q = new_q.copy()
            if s >= 1.0:
                self.q = p.goal.copy()
                self.qd[:] = 0.0
                self.profile = None
                if self.path:
                    self._start_profile(*self.path.pop(0))
                else:
                    self.mode = "idle"
        elif self.mode == "servoj":
            self.servo_elapsed += dt
            s = min(self.servo_elapsed / self.servo_time, 1.0)
            wanted = self.servo_from + (self.servo_to - self.servo_from) * s
            velocity = np.clip((wanted - self.q) / dt, -self.max_velocity, self.max_velocity)
            self.q = self.q + velocity * dt
            self.qd = velocity
            self.target_q = wanted
        elif self.mode == "speedj":
            change = np.clip(self.speed_target * self.speed_fraction - self.qd, -self.speed_accel * dt, self.speed_accel * dt)
            self.qd = np.clip(self.qd + change, -self.max_velocity, self.max_velocity)
            self.q = self.q + self.qd * dt
            self.target_q = self.q.copy()
        elif self.mode == "stopj":
            change = np.clip(-self.qd, -self.stop_decel * dt, self.stop_decel * dt)
            self.qd = self.qd + change
            self.q = self.q + self.qd * dt
            self.target_q = self.q.copy()
            if not np.any(self.qd):
                self.mode = "idle"
        else:
            self.qd[:] = 0.0
        self.qdd = (self.qd - previous_qd) / dt
        beyond = (self.q < self.lower) | (self.q > self.upper)
        if beyond.any():
            joint = int(np.argmax(beyond))
            self.q = np.clip(self.q, self.lower, self.upper)
            self.limit_hit = f"joint {joint} reached its position limit"
            self.halt()

    def flange_pose(self) -> np.ndarray:
        return dh_base_from_flange(self.q)


# -- the control script ----------------------------------------------------------------------
@dataclass(frozen=True)
class PathEntry:
    """One move of a path injected into the script."""

    kind: str  # movej | movel | movep
    target: np.ndarray
    accel: float
    vel: float
    blend: float


_MOVE = re.compile(
    r"(movej|movel|movep)\(\s*(p?)\[([^\]]*)\]\s*,\s*a\s*=\s*([-+0-9.eE]+)\s*,\s*v\s*=\s*([-+0-9.eE]+)"
    r"(?:\s*,\s*r\s*=\s*([-+0-9.eE]+))?\s*\)"
)
_OFFSET = re.compile(r"reg_offset_(float|int)\s*=\s*(\d+)")
_WRITE_INT = re.compile(r"write_output_integer_register\(\s*(\d+)\s*(?:\+\s*(\d+))?\s*,\s*(-?\d+)\s*\)")


@dataclass
class Program:
    """A program received on a script port, as far as the emulator understands it."""

    name: str
    text: str
    is_rtde_control: bool
    float_offset: int = 0
    int_offset: int = 0
    path: list[PathEntry] = field(default_factory=list)
    register_writes: list[tuple[int, int]] = field(default_factory=list)


def parse_program(text: str) -> Program:
    """Recognise ur-rtde's control script (offsets, injected path) or another program."""
    match = re.search(r"^\s*(?:def|sec)\s+(\w+)\s*\(", text, re.MULTILINE)
    name = match.group(1) if match else "<commands>"
    is_control = "rtde_control" in name or "read_input_integer_reg" in text
    program = Program(name=name, text=text, is_rtde_control=is_control)
    for kind, value in _OFFSET.findall(text):
        if kind == "float":
            program.float_offset = int(value)
        else:
            program.int_offset = int(value)
    body = _function_body(text, "exec_move_path")
    for kind, pose, values, accel, vel, blend in _MOVE.findall(body):
        numbers = np.array([float(v) for v in values.split(",") if v.strip()])
        program.path.append(PathEntry(kind if not pose else f"{kind}_pose", numbers, float(accel), float(vel), float(blend or 0)))
    if not is_control:
        for register, offset, value in _WRITE_INT.findall(text):
            program.register_writes.append((int(register) + int(offset or 0), int(value)))
    return program


def _function_body(text: str, name: str) -> str:
    start = text.find(f"def {name}(")
    if start < 0:
        return ""
    end = text.find("\n    end", start)
    return text[start : end if end > 0 else len(text)]


class AsyncProgress:
    """Output integer register 2 of the control script: async operation id, count, progress."""

    def __init__(self) -> None:
        self.write_count = 0
        self.operation_id = 0
        self.value = 0

    def write(self, progress: int) -> int:
        self.write_count = (self.write_count + 1) % 128
        if progress == 0:
            self.operation_id = (self.operation_id + 1) % 128
        value = self.write_count * 65536 + self.operation_id * 16777216
        if progress >= 0:
            value += min(progress, 32767) + 32768
        self.value = value
        return value


class ControlScript:
    """ur-rtde's control script as the controller would run it, one call per control cycle.

    ``inputs`` are the RTDE input registers (by name) and ``outputs`` the output registers the
    script writes; the emulator owns both tables and shares them with the RTDE sessions.
    """

    def __init__(self, program: Program, arm: EmulatedArm, inputs: dict[str, float | int], outputs: dict[str, float | int]) -> None:
        self.program = program
        self.arm = arm
        self.inputs = inputs
        self.outputs = outputs
        self.fo, self.io = program.float_offset, program.int_offset
        self.running = True
        self.executing = False
        self.waiting_for: str | None = None  # a blocking command the main loop waits on
        self.progress = AsyncProgress()
        self.async_running = False
        self.watchdog_period_s: float | None = None
        self.tcp_offset = np.zeros(6)
        self.payload = 0.0
        self.last_command = 0
        self.stop_reason = ""
        for i in range(3):
            self.outputs[f"output_int_register_{i + self.io}"] = 0
        self.outputs[f"output_int_register_{2 + self.io}"] = self.progress.write(-1)

    # register helpers
    def din(self, i: int) -> float:
        return float(self.inputs.get(f"input_double_register_{i + self.fo}", 0.0))

    def iin(self, i: int) -> int:
        return int(self.inputs.get(f"input_int_register_{i + self.io}", 0))

    def dvec(self, start: int, n: int = 6) -> np.ndarray:
        return np.array([self.din(start + k) for k in range(n)])

    def set_int(self, i: int, value: int) -> None:
        self.outputs[f"output_int_register_{i + self.io}"] = int(value)

    def set_double(self, i: int, value: float) -> None:
        self.outputs[f"output_double_register_{i + self.fo}"] = float(value)

    def set_doubles(self, values: np.ndarray) -> None:
        for k, v in enumerate(values):
            self.set_double(k, float(v))

    def end(self, reason: str) -> None:
        """The program stops (stop script, protective stop, dashboard stop, watchdog)."""
        if self.running:
            log.info("control script ended: %s", reason)
        self.running = False
        self.stop_reason = reason
        if self.async_running:
            self.async_running = False
            self.set_int(2, self.progress.write(-1))

    # the main loop, once per cycle
    def tick(self) -> None:
        if not self.running:
            return
        if self.waiting_for is not None:
            if not self.arm.move_done:
                return
            self.waiting_for = None
            self.set_int(0, CONTROLLER_DONE)
        if self.async_running and self.arm.move_done:
            self.async_running = False
            self.set_int(2, self.progress.write(-1))
        cmd = self.iin(0)
        self.last_command = cmd
        if cmd in REALTIME_COMMANDS:
            self._realtime(cmd)
            self.set_int(0, CONTROLLER_READY)
        elif cmd == CMD.NO_CMD:
            self.executing = False
            self.set_int(0, CONTROLLER_READY)
        elif not self.executing:
            self.executing = True
            self._command(cmd)

    def _realtime(self, cmd: int) -> None:
        if cmd == CMD.SERVOJ:
            self.arm.servoj(self.dvec(0), self.din(8))
        elif cmd == CMD.SPEEDJ:
            self.arm.speedj(self.dvec(0), self.din(6))
        elif cmd == CMD.GET_STEPTIME:
            self.set_double(0, self.arm.dt)
        elif cmd == CMD.GET_ACTUAL_JOINT_POSITIONS_HISTORY:
            self.set_doubles(self.arm.q)
        elif cmd == CMD.GET_JOINT_TORQUES:
            self.set_doubles(np.zeros(6))
        # servol, speedl, force mode, ...: not emulated (the arm holds)

    def _done(self) -> None:
        self.set_int(0, CONTROLLER_DONE)

    def _command(self, cmd: int) -> None:
        arm = self.arm
        if cmd in (CMD.MOVEJ, CMD.MOVE_PATH):
            asynchronous = self.iin(1) == 1
            if cmd == CMD.MOVEJ:
                arm.movej(self.dvec(0), accel=self.din(7), vel=self.din(6))
            else:
                path = [(e.target, e.accel, e.vel) for e in self.program.path if e.kind == "movej"]
                skipped = len(self.program.path) - len(path)
                if skipped:
                    log.warning("path: %d Cartesian moves are not emulated and were skipped", skipped)
                arm.move_path(path)
            if asynchronous:
                self.async_running = True
                self.set_int(2, self.progress.write(0))
                self._done()
            else:
                self.waiting_for = "move"
        elif cmd in (CMD.STOPJ, CMD.STOPL):
            arm.stopj(self.din(0) or 2.0)
            if self.iin(1) == 1:  # asynchronous stop
                self._done()
            else:
                self.waiting_for = "stop"
        elif cmd in (CMD.SERVO_STOP, CMD.SPEED_STOP):
            arm.stopj(self.din(0) or 10.0)
            self.waiting_for = "stop"
        elif cmd == CMD.STOP_SCRIPT:
            arm.stopj(10.0)
            self.end("stopped by the client")
        elif cmd == CMD.PROTECTIVE_STOP:
            self.protective_stop_requested = True
            self._done()
        elif cmd == CMD.SET_WATCHDOG:
            frequency = self.din(0)
            self.watchdog_period_s = 1.0 / frequency if frequency > 0 else None
            self._done()
        elif cmd == CMD.GET_FORWARD_KINEMATICS_DEFAULT:
            self.set_doubles(pose_from_matrix(arm.flange_pose() @ matrix_from_pose(self.tcp_offset)))
            self._done()
        elif cmd == CMD.GET_FORWARD_KINEMATICS_ARGS:
            q, offset = self.dvec(0), self.dvec(6)
            self.set_doubles(pose_from_matrix(dh_base_from_flange(q) @ matrix_from_pose(offset)))
            self._done()
        elif cmd == CMD.IS_STEADY:
            self.set_int(1, int(not np.any(np.abs(arm.qd) > 1e-4)))
            self._done()
        elif cmd == CMD.IS_JOINTS_WITHIN_SAFETY_LIMITS:
            q = self.dvec(0)
            self.set_int(1, int(bool(np.all((q >= arm.lower) & (q <= arm.upper)))))
            self._done()
        elif cmd == CMD.IS_POSE_WITHIN_SAFETY_LIMITS:
            self.set_int(1, 1)
            self._done()
        elif cmd == CMD.SET_TCP:
            self.tcp_offset = self.dvec(0)
            self._done()
        elif cmd == CMD.GET_TCP_OFFSET:
            self.set_doubles(self.tcp_offset)
            self._done()
        elif cmd == CMD.SET_PAYLOAD:
            self.payload = self.din(0)
            self._done()
        elif cmd == CMD.GET_TARGET_WAYPOINT:
            self.set_doubles(arm.target_q)
            self._done()
        elif cmd in (CMD.GET_INVERSE_KINEMATICS_ARGS, CMD.GET_INVERSE_KINEMATICS_DEFAULT):
            log.warning("inverse kinematics is not emulated; answering the current joint positions")
            self.set_doubles(arm.q)
            self._done()
        else:
            log.info("control script command %d is not emulated; acknowledged", cmd)
            self._done()

    protective_stop_requested = False


# -- the gripper -----------------------------------------------------------------------------
@dataclass
class EmulatedGripper:
    """A Robotiq 2F-85 behind the URCap socket (63352): registers ACT GTO POS PRE SPE FOR OBJ STA FLT."""

    dt: float = 0.002
    max_width_m: float = 0.085
    activation_s: float = 0.3
    object_width_m: float | None = None  # an object between the fingers, if any

    def __post_init__(self) -> None:
        self.act = 0
        self.gto = 0
        self.sta = 0  # 0 reset, 1 activating, 3 active
        self.pre = 0
        self.position = 0.0  # 0 = open, 255 = closed
        self.spe = 255
        self.force = 150
        self.obj = 0  # 0 moving, 1 contact opening, 2 contact closing, 3 at the requested position
        self.flt = 0
        self._activation_left = 0.0

    def width_of(self, position: float) -> float:
        return self.max_width_m * (1.0 - position / 255.0)

    def position_of(self, width_m: float) -> float:
        return 255.0 * (1.0 - width_m / self.max_width_m)

    def set(self, name: str, value: int) -> bool:
        value = int(value)
        if name == "ACT":
            self.act = 1 if value else 0
            if self.act and self.sta != 3:
                self.sta, self._activation_left = 1, self.activation_s
            elif not self.act:
                self.sta, self.gto, self.obj = 0, 0, 0
        elif name == "GTO":
            self.gto = 1 if value else 0
            if self.gto:
                self.obj = 0
        elif name == "POS":
            self.pre = max(0, min(255, value))
            self.obj = 0
        elif name == "SPE":
            self.spe = max(0, min(255, value))
        elif name == "FOR":
            self.force = max(0, min(255, value))
        elif name in ("MOD", "ATR", "ARD", "LBP", "LRP", "LBL", "LRL", "LBJ"):
            pass
        else:
            return False
        return True

    def get(self, name: str) -> int | None:
        values = {
            "ACT": self.act, "GTO": self.gto, "STA": self.sta, "PRE": self.pre, "POS": round(self.position),
            "SPE": self.spe, "FOR": self.force, "OBJ": self.obj, "FLT": self.flt, "COU": 0,
        }
        return values.get(name)

    def step(self) -> None:
        dt = self.dt
        if self.sta == 1:
            self._activation_left -= dt
            if self._activation_left <= 0:
                self.sta = 3
                self.obj = 3
            return
        if self.sta != 3 or not self.gto or self.obj != 0:
            return
        speed_m_s = 0.02 + (0.15 - 0.02) * self.spe / 255.0
        step = speed_m_s * dt / self.max_width_m * 255.0
        goal = float(self.pre)
        contact = None
        if self.object_width_m is not None:
            contact = self.position_of(self.object_width_m)
        if goal > self.position:
            if contact is not None and self.position <= contact < goal:
                goal = contact
            self.position = min(self.position + step, goal)
        else:
            self.position = max(self.position - step, goal)
        if abs(self.position - goal) < 1e-9:
            self.obj = 2 if goal != float(self.pre) else 3
