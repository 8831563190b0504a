"""A pure-Python emulator of a UR e-Series controller's network interfaces (``telepick emulate-ur``).

It serves, on one host address:

| port | what |
|---|---|
| 30004 | RTDE (protocol 2): version, controller version, output/input recipes, start/pause, data at 500 Hz |
| 29999 | the dashboard server: power, brakes, play/stop, modes, unlock protective stop, ... |
| 30001-30003 | the script ports: programs sent there run (ur-rtde's control script is recognised) |
| 63352 | the Robotiq gripper socket (URCap protocol) |
| control (29990) | fault injection and inspection, one text command per line (not a UR port) |

Enough of the controller that the unmodified ur-rtde client connects, reads state, and runs
``moveJ``, ``servoJ``, ``speedJ`` and ``stopJ`` against it; the motion itself comes from
:mod:`telepick.robot.ur_machine`. Faults: protective stop, emergency stop (and its release),
dropped sockets, stalled data, and forgotten recipes (the session stays open but the controller
no longer streams until the client sets its recipes up again).

Everything runs on one asyncio loop, in a thread of its own (:meth:`URControllerEmulator.start`)
or in the foreground (:func:`main`). The ur-rtde client holds the GIL while it blocks, so tests
run the emulator in a separate process.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import contextlib
import json
import logging
import struct
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .scan import HOME_POSITIONS_RAD
from .ur_machine import (
    ControlScript,
    EmulatedArm,
    EmulatedGripper,
    Program,
    parse_program,
    pose_from_matrix,
)
from .ur_protocol import (
    DATA_PACKAGE,
    GET_URCONTROL_VERSION,
    HEADER,
    PAUSE,
    REQUEST_PROTOCOL_VERSION,
    ROBOT_STATUS_POWER_ON,
    ROBOT_STATUS_PROGRAM_RUNNING,
    SETUP_INPUTS,
    SETUP_OUTPUTS,
    START,
    TYPE_FORMATS,
    RobotModeCode,
    RuntimeState,
    SafetyModeCode,
    SafetyStatusBit,
    frame,
    input_type,
    output_type,
)

__all__ = ["EmulatorConfig", "EmulatorProcess", "URControllerEmulator", "main", "spawn_emulator"]

log = logging.getLogger("telepick.robot.emulator")

DASHBOARD_WELCOME = "Connected: Universal Robots Dashboard Server"


@dataclass
class EmulatorConfig:
    """Where and how the emulator runs."""

    host: str = "127.0.0.1"
    rtde_port: int = 30004
    dashboard_port: int = 29999
    script_ports: tuple[int, ...] = (30001, 30002, 30003)
    gripper_port: int = 63352
    control_port: int | None = 29990
    rate_hz: float = 500.0
    version: tuple[int, int, int, int] = (5, 15, 0, 11111)
    initial_q: tuple[float, ...] = HOME_POSITIONS_RAD
    powered: bool = True  # start powered on with brakes released (False: POWER_OFF)
    protective_stop_lockout_s: float = 5.0  # the controller refuses an unlock this soon
    power_on_s: float = 0.2  # how long POWER_OFF -> IDLE and IDLE -> RUNNING take
    gripper_activation_s: float = 0.3


@dataclass(eq=False)
class _RtdeSession:
    """One RTDE client connection."""

    transport: asyncio.Transport
    buffer: bytearray = field(default_factory=bytearray)
    protocol_version: int = 1
    output_names: list[str] = field(default_factory=list)
    output_types: list[str] = field(default_factory=list)
    output_codes: list[str] = field(default_factory=list)
    output_struct: struct.Struct | None = None
    output_recipe_id: int = 0
    output_every: int = 1
    inputs: dict[int, tuple[list[str], struct.Struct]] = field(default_factory=dict)
    owned_inputs: set[str] = field(default_factory=set)
    started: bool = False
    packages_sent: int = 0
    packages_dropped: int = 0


class _Lines(asyncio.Protocol):
    """A line-based text server connection (dashboard, gripper, control)."""

    def __init__(self, emulator: URControllerEmulator, handler: Callable[[str], str | None], welcome: str | None, group: set) -> None:
        self.emulator, self.handler, self.welcome, self.group = emulator, handler, welcome, group
        self.buffer = b""
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self.group.add(self)
        if self.welcome:
            transport.write((self.welcome + "\n").encode())  # type: ignore[attr-defined]

    def connection_lost(self, exc: Exception | None) -> None:
        self.group.discard(self)

    def data_received(self, data: bytes) -> None:
        self.buffer += data
        while b"\n" in self.buffer:
            raw, self.buffer = self.buffer.split(b"\n", 1)
            line = raw.decode(errors="replace").strip()
            if not line:
                continue
            try:
                reply = self.handler(line)
            except Exception as error:  # never let a bad line kill the server
                log.exception("error handling %r", line)
                reply = f"error: {error}"
            if reply is not None and self.transport is not None:
                self.transport.write((reply + "\n").encode())
            if reply == "Disconnected" and self.transport is not None:
                self.transport.close()


class _Script(asyncio.Protocol):
    """A script port connection: complete programs are handed to the emulator."""

    def __init__(self, emulator: URControllerEmulator, port: int) -> None:
        self.emulator, self.port = emulator, port
        self.text = ""
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self.emulator._script_connections.add(self)

    def connection_lost(self, exc: Exception | None) -> None:
        self.emulator._script_connections.discard(self)
        if self.text.strip():
            self._flush(final=True)

    def data_received(self, data: bytes) -> None:
        self.text += data.decode(errors="replace")
        self._flush(final=False)

    def _flush(self, *, final: bool) -> None:
        """Split the stream into programs: ``def``/``sec`` ... top-level ``end``, or single lines."""
        while self.text:
            lines = self.text.split("\n")
            first = lines[0].strip()
            if not first:
                self.text = "\n".join(lines[1:])
                continue
            if first.startswith(("def ", "sec ")):
                for i, line in enumerate(lines[1:], start=1):
                    if line.rstrip() == "end":
                        program, self.text = "\n".join(lines[: i + 1]), "\n".join(lines[i + 1 :])
                        self.emulator.run_program(program, self.port)
                        break
                else:
                    if final:
                        self.emulator.run_program(self.text, self.port)
                        self.text = ""
                    return
            elif len(lines) > 1 or final:
                self.emulator.run_program(lines[0], self.port)
                self.text = "\n".join(lines[1:])
            else:
                return


class _Rtde(asyncio.Protocol):
    def __init__(self, emulator: URControllerEmulator) -> None:
        self.emulator = emulator
        self.session: _RtdeSession | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.session = _RtdeSession(transport)  # type: ignore[arg-type]
        self.emulator._rtde_sessions.add(self.session)
        with contextlib.suppress(OSError, AttributeError):
            import socket

            transport.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def connection_lost(self, exc: Exception | None) -> None:
        if self.session is not None:
            self.emulator._release_session(self.session)

    def data_received(self, data: bytes) -> None:
        session = self.session
        if session is None:
            return
        session.buffer += data
        while len(session.buffer) >= HEADER.size:
            size, kind = HEADER.unpack_from(session.buffer)
            if size < HEADER.size:
                log.warning("RTDE: bad package size %d; closing", size)
                session.transport.close()
                return
            if len(session.buffer) < size:
                return
            payload = bytes(session.buffer[HEADER.size : size])
            del session.buffer[:size]
            try:
                self.emulator._rtde_package(session, kind, payload)
            except Exception:
                log.exception("RTDE: bad package of type %r", chr(kind))


class URControllerEmulator:
    """The controller: arm, program, safety, gripper, and the servers around them."""

    def __init__(self, config: EmulatorConfig | None = None) -> None:
        self.config = config or EmulatorConfig()
        self.dt = 1.0 / self.config.rate_hz
        self.arm = EmulatedArm(np.array(self.config.initial_q, dtype=float), dt=self.dt)
        self.gripper = EmulatedGripper(dt=self.dt, activation_s=self.config.gripper_activation_s)
        self.inputs: dict[str, float | int] = {}
        self.outputs: dict[str, float | int] = {}
        self.script: ControlScript | None = None
        self.program_name = "<none>"
        self.robot_mode = RobotModeCode.RUNNING if self.config.powered else RobotModeCode.POWER_OFF
        self.safety_mode = SafetyModeCode.NORMAL
        self.estop_pressed = False
        self.protective_stop_at: float | None = None
        self.mode_change_at: float | None = None  # pending POWER_OFF->IDLE or IDLE->RUNNING
        self.mode_target: RobotModeCode | None = None
        self.time_s = 0.0
        self.cycles = 0
        self.stall_until: float | None = None
        self.last_input_s = 0.0
        self.events: list[str] = []  # what happened, for tests and the control port
        self._rtde_sessions: set[_RtdeSession] = set()
        self._script_connections: set[_Script] = set()
        self._line_connections: set[_Lines] = set()
        self._servers: list[asyncio.Server] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stopped: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    async def serve(self) -> None:
        """Bind every port and run the control cycle until cancelled."""
        self._loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        cfg = self.config
        loop = self._loop
        try:
            self._servers.append(await loop.create_server(lambda: _Rtde(self), cfg.host, cfg.rtde_port, reuse_address=True))
            self._servers.append(
                await loop.create_server(
                    lambda: _Lines(self, self.dashboard, DASHBOARD_WELCOME, self._line_connections), cfg.host, cfg.dashboard_port, reuse_address=True
                )
            )
            for port in cfg.script_ports:
                self._servers.append(await loop.create_server(lambda port=port: _Script(self, port), cfg.host, port, reuse_address=True))
            self._servers.append(
                await loop.create_server(lambda: _Lines(self, self.gripper_command, None, self._line_connections), cfg.host, cfg.gripper_port, reuse_address=True)
            )
            if cfg.control_port:
                self._servers.append(
                    await loop.create_server(lambda: _Lines(self, self.control, None, set()), cfg.host, cfg.control_port, reuse_address=True)
                )
        except BaseException:
            for server in self._servers:
                server.close()
            raise
        log.info("UR controller emulator up on %s (RTDE %d, dashboard %d, scripts %s, gripper %d, control %s)",
                 cfg.host, cfg.rtde_port, cfg.dashboard_port, cfg.script_ports, cfg.gripper_port, cfg.control_port)
        self._ready.set()
        try:
            await self._cycle_loop()
        finally:
            for server in self._servers:
                server.close()
            self.drop_sockets(record=False)
            self._servers.clear()

    def start(self, timeout_s: float = 10.0) -> URControllerEmulator:
        """Run in a background thread; returns once every port is bound."""

        def target() -> None:
            try:
                asyncio.run(self.serve())
            except BaseException as error:  # noqa: BLE001 - reported to start()
                self._error = error
                self._ready.set()

        self._thread = threading.Thread(target=target, name="ur-emulator", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s) or self._error is not None:
            raise RuntimeError(f"the UR emulator did not start: {self._error}")
        return self

    def close(self) -> None:
        """Stop the background thread (if :meth:`start` started one)."""
        loop = self._loop
        if loop is not None and self._thread is not None and loop.is_running():
            loop.call_soon_threadsafe(self._cancel_all)
            self._thread.join(5.0)

    def _cancel_all(self) -> None:
        for task in asyncio.all_tasks():
            task.cancel()

    def call(self, fn: Callable[[], Any], timeout_s: float = 5.0) -> Any:
        """Run ``fn`` on the emulator's loop (thread-safe) and return its result."""
        assert self._loop is not None
        future: concurrent.futures.Future = concurrent.futures.Future()

        def run() -> None:
            try:
                future.set_result(fn())
            except BaseException as error:  # noqa: BLE001
                future.set_exception(error)

        self._loop.call_soon_threadsafe(run)
        return future.result(timeout_s)

    # -- the control cycle -------------------------------------------------------------------
    async def _cycle_loop(self) -> None:
        period = self.dt
        start = time.monotonic()
        next_tick = start
        skipped = 0  # cycles the host lost (the controller's clock stays on its 2 ms grid)
        while True:
            now = time.monotonic()
            behind = int((now - start) / period) - self.cycles - skipped
            if behind > 50:  # stalled by the host: skip ahead rather than race
                skipped += behind - 1
                behind = 1
            for _ in range(max(behind, 1)):
                self._step()
            self._publish()
            next_tick += period
            if next_tick < now - period:
                next_tick = now
            await asyncio.sleep(max(next_tick - time.monotonic(), 0.0))

    def _step(self) -> None:
        """One 2 ms control cycle: modes, program, watchdog, arm, gripper."""
        self.cycles += 1
        self.time_s = self.cycles * self.dt
        if self.mode_target is not None and self.mode_change_at is not None and self.time_s >= self.mode_change_at:
            self.robot_mode, self.mode_target, self.mode_change_at = self.mode_target, None, None
            self._event(f"robot mode {self.robot_mode.name}")
        script = self.script
        if script is not None and script.running:
            if script.watchdog_period_s is not None and self.time_s - self.last_input_s > script.watchdog_period_s:
                self._end_program(f"RTDE input watchdog: no input for {script.watchdog_period_s:.3f} s")
            else:
                script.tick()
                if script.protective_stop_requested:
                    script.protective_stop_requested = False
                    self.protective_stop("triggered by the program")
        self.arm.step()
        if self.arm.limit_hit:
            reason, self.arm.limit_hit = self.arm.limit_hit, None
            self.protective_stop(reason)
        self.gripper.step()

    @property
    def program_running(self) -> bool:
        return self.script is not None and self.script.running

    def _end_program(self, reason: str) -> None:
        if self.script is not None and self.script.running:
            self.script.end(reason)
            self._event(f"program stopped: {reason}")
        self.arm.stopj(20.0)

    def _event(self, text: str) -> None:
        self.events.append(f"{self.time_s:.3f} {text}")
        del self.events[:-200]
        log.info("%s", text)

    # -- state as RTDE outputs -----------------------------------------------------------------
    def output_values(self) -> dict[str, Any]:
        """Every output variable's value now (registers included)."""
        arm = self.arm
        flange = arm.flange_pose()
        tcp_offset = self.script.tcp_offset if self.script is not None else np.zeros(6)
        from .ur_machine import matrix_from_pose

        tcp = pose_from_matrix(flange @ matrix_from_pose(tcp_offset))
        status = (ROBOT_STATUS_POWER_ON if self.robot_mode >= RobotModeCode.POWER_ON else 0) | (
            ROBOT_STATUS_PROGRAM_RUNNING if self.program_running else 0
        )
        bits = 0
        mode = self.safety_mode
        bits |= {SafetyModeCode.NORMAL: 1 << SafetyStatusBit.NORMAL_MODE, SafetyModeCode.REDUCED: 1 << SafetyStatusBit.REDUCED_MODE,
                 SafetyModeCode.PROTECTIVE_STOP: 1 << SafetyStatusBit.PROTECTIVE_STOPPED,
                 SafetyModeCode.ROBOT_EMERGENCY_STOP: (1 << SafetyStatusBit.ROBOT_EMERGENCY_STOPPED) | (1 << SafetyStatusBit.EMERGENCY_STOPPED),
                 SafetyModeCode.FAULT: 1 << SafetyStatusBit.FAULT}.get(mode, 0)
        running = self.program_running
        values: dict[str, Any] = {
            "timestamp": self.time_s,
            "target_q": arm.target_q, "target_qd": arm.qd, "target_qdd": arm.qdd,
            "actual_q": arm.q, "actual_qd": arm.qd, "actual_qdd": arm.qdd,
            "actual_TCP_pose": tcp, "target_TCP_pose": tcp,
            "robot_mode": int(self.robot_mode), "safety_mode": int(mode), "safety_status": int(mode),
            "joint_mode": [253 if self.robot_mode == RobotModeCode.RUNNING else 255] * 6,
            "robot_status_bits": status, "safety_status_bits": bits,
            "runtime_state": int(RuntimeState.PLAYING if running else RuntimeState.STOPPED),
            "speed_scaling": arm.speed_fraction, "target_speed_fraction": arm.speed_fraction,
            "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0 if self.robot_mode >= RobotModeCode.IDLE else 0.0,
            "actual_robot_current": 0.5, "joint_temperatures": [30.0] * 6, "actual_execution_time": 0.2,
            "actual_tool_accelerometer": [0.0, 0.0, 9.81], "payload": self.script.payload if self.script else 0.0,
            "elbow_position": flange[:3, 3] * 0.0,
        }
        values.update(self.inputs)
        values.update(self.outputs)
        return values

    def _publish(self) -> None:
        if self.stall_until is not None:
            if time.monotonic() < self.stall_until:
                return
            self.stall_until = None
            self._event("data flows again after a stall")
        sessions = [s for s in self._rtde_sessions if s.started and s.output_struct is not None]
        if not sessions:
            return
        values = self.output_values()
        for session in sessions:
            if self.cycles % session.output_every:
                continue
            if session.transport.get_write_buffer_size() > 256 * 1024:  # the client does not read
                session.packages_dropped += 1
                continue
            flat: list[Any] = []
            for name, rtde_type in zip(session.output_names, session.output_types, strict=True):
                value = values.get(name)
                if value is None:
                    value = _DEFAULTS[rtde_type]
                if isinstance(value, np.ndarray | list | tuple):
                    flat.extend(value)
                else:
                    flat.append(value)
            try:
                body = session.output_struct.pack(*_coerce(session.output_codes, flat))
            except struct.error:
                log.exception("cannot pack outputs %s", session.output_names)
                session.started = False
                continue
            prefix = bytes([session.output_recipe_id]) if session.protocol_version >= 2 else b""
            session.transport.write(frame(DATA_PACKAGE, prefix + body))
            session.packages_sent += 1

    # -- RTDE ----------------------------------------------------------------------------------
    def _rtde_package(self, session: _RtdeSession, kind: int, payload: bytes) -> None:
        reply = session.transport.write
        if kind == REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", payload[:2])
            accepted = version in (1, 2)
            if accepted:
                session.protocol_version = version
            reply(frame(REQUEST_PROTOCOL_VERSION, bytes([int(accepted)])))
        elif kind == GET_URCONTROL_VERSION:
            reply(frame(GET_URCONTROL_VERSION, struct.pack(">IIII", *self.config.version)))
        elif kind == SETUP_OUTPUTS:
            if session.protocol_version >= 2:
                (frequency,) = struct.unpack(">d", payload[:8])
                names_text = payload[8:].decode()
            else:
                frequency, names_text = 125.0, payload.decode()
            names = [n.strip() for n in names_text.split(",") if n.strip()]
            types = [output_type(n) or "NOT_FOUND" for n in names]
            ok = "NOT_FOUND" not in types and 0 < frequency <= self.config.rate_hz
            if ok:
                session.output_names = names
                session.output_types = types
                session.output_codes = _codes(types)
                session.output_struct = struct.Struct(">" + "".join(TYPE_FORMATS[t] for t in types))
                session.output_recipe_id = 1
                session.output_every = max(1, round(self.config.rate_hz / frequency))
            else:
                log.warning("RTDE output recipe refused: %s at %.1f Hz", [n for n, t in zip(names, types, strict=True) if t == "NOT_FOUND"], frequency)
            reply(frame(SETUP_OUTPUTS, bytes([1 if ok else 0]) + ",".join(types).encode()))
        elif kind == SETUP_INPUTS:
            names = [n.strip() for n in payload.decode().split(",") if n.strip()]
            types: list[str] = []
            for name in names:
                rtde_type = input_type(name)
                owner = self._input_owner(name)
                types.append("NOT_FOUND" if rtde_type is None else "IN_USE" if owner not in (None, session) else rtde_type)
            ok = all(t in TYPE_FORMATS for t in types)
            recipe_id = 0
            if ok:
                recipe_id = len(session.inputs) + 1
                if recipe_id > 255:
                    ok, recipe_id = False, 0
                else:
                    session.inputs[recipe_id] = (names, struct.Struct(">" + "".join(TYPE_FORMATS[t] for t in types)))
                    session.owned_inputs.update(names)
            reply(frame(SETUP_INPUTS, bytes([recipe_id]) + ",".join(types).encode()))
        elif kind == START:
            ok = session.output_struct is not None or bool(session.inputs)
            session.started = ok
            if not ok:
                self._event("RTDE start refused: no recipe set up")
            reply(frame(START, bytes([int(ok)])))
        elif kind == PAUSE:
            session.started = False
            reply(frame(PAUSE, bytes([1])))
        elif kind == DATA_PACKAGE:
            recipe_id = payload[0]
            recipe = session.inputs.get(recipe_id)
            if recipe is None:
                return  # the controller ignores packages for unknown recipes
            names, layout = recipe
            values = layout.unpack(payload[1 : 1 + layout.size])
            for name, value in zip(names, values, strict=True):
                self.inputs[name] = value
            self.last_input_s = self.time_s
            if "speed_slider_mask" in names and int(self.inputs.get("speed_slider_mask", 0)) & 1:
                self.arm.speed_fraction = float(np.clip(self.inputs.get("speed_slider_fraction", 1.0), 0.0, 1.0))
        else:
            log.warning("RTDE: unknown package type %d", kind)

    def _input_owner(self, name: str) -> _RtdeSession | None:
        for session in self._rtde_sessions:
            if name in session.owned_inputs:
                return session
        return None

    def _release_session(self, session: _RtdeSession) -> None:
        self._rtde_sessions.discard(session)
        session.owned_inputs.clear()

    # -- programs ------------------------------------------------------------------------------
    def run_program(self, text: str, port: int) -> None:
        """A program arrived on a script port: start it (a new ``def`` replaces the running one)."""
        program = parse_program(text)
        stripped = text.strip()
        if not stripped.startswith(("def ", "sec ")):
            self._single_command(stripped)
            return
        if stripped.startswith("sec "):
            self._event(f"secondary program {program.name} run")
            return
        if self.robot_mode != RobotModeCode.RUNNING or self.safety_mode != SafetyModeCode.NORMAL:
            self._event(f"program {program.name} not started: robot mode {self.robot_mode.name}, safety {self.safety_mode.name}")
            return
        if self.program_running:
            self._end_program("replaced by a new program")
        self.program_name = program.name
        if program.is_rtde_control:
            self.script = ControlScript(program, self.arm, self.inputs, self.outputs)
            self.last_input_s = self.time_s
            self._event(f"control script started (port {port}, register offsets {program.int_offset}/{program.float_offset}, "
                        f"path of {len(program.path)})")
        else:
            self._run_other(program)

    def _run_other(self, program: Program) -> None:
        """A program the emulator does not understand: apply its register writes, then end."""
        script = ControlScript(program, self.arm, self.inputs, self.outputs)
        self.script = script
        for register, value in program.register_writes:
            self.outputs[f"output_int_register_{register}"] = value
        self._event(f"program {program.name} ran ({len(program.register_writes)} register writes emulated)")
        assert self._loop is not None
        self._loop.call_later(0.05, lambda: script.end("program finished"))

    def _single_command(self, line: str) -> None:
        if line.startswith(("stopj", "stopl")):
            self.arm.stopj(_first_number(line, 2.0))
            self._event(f"script command: {line}")
        elif line:
            self._event(f"script command ignored: {line[:60]}")

    # -- safety --------------------------------------------------------------------------------
    def protective_stop(self, reason: str = "injected") -> None:
        """Stop the arm and the program; the dashboard must unlock it (not before the lockout)."""
        if self.safety_mode == SafetyModeCode.PROTECTIVE_STOP:
            return
        self.arm.halt()
        if self.script is not None:
            self.script.end(f"protective stop: {reason}")
        self.safety_mode = SafetyModeCode.PROTECTIVE_STOP
        self.protective_stop_at = self.time_s
        self._event(f"protective stop: {reason}")

    def emergency_stop(self) -> None:
        """The emergency stop button: arm powered off, program stopped until release and power on."""
        self.arm.halt()
        if self.script is not None:
            self.script.end("emergency stop")
        self.estop_pressed = True
        self.safety_mode = SafetyModeCode.ROBOT_EMERGENCY_STOP
        self.robot_mode = RobotModeCode.POWER_OFF
        self.mode_target = None
        self._event("emergency stop pressed")

    def release_emergency_stop(self) -> None:
        if self.estop_pressed:
            self.estop_pressed = False
            self.safety_mode = SafetyModeCode.NORMAL
            self._event("emergency stop released")

    def drop_sockets(self, *, record: bool = True) -> None:
        """Abort every client connection (RTDE, dashboard, scripts, gripper)."""
        for session in list(self._rtde_sessions):
            session.transport.abort()
        for connection in list(self._script_connections) + list(self._line_connections):
            if connection.transport is not None:
                connection.transport.abort()
        if record:
            self._event("dropped every socket")

    def stall(self, seconds: float) -> None:
        """Stop streaming outputs for ``seconds`` (sockets stay open; inputs still work)."""
        self.stall_until = time.monotonic() + seconds
        self._event(f"data stalled for {seconds:.2f} s")

    def forget_recipes(self) -> None:
        """Lose every session's recipes (streaming stops; START without new recipes is refused)."""
        for session in self._rtde_sessions:
            session.started = False
            session.output_struct = None
            session.output_names = []
            session.inputs.clear()
            session.owned_inputs.clear()
        self._event("RTDE recipes forgotten")

    # -- dashboard -----------------------------------------------------------------------------
    def dashboard(self, line: str) -> str:
        """One dashboard command and its reply (the PolyScope 5 wording)."""
        command = line.strip()
        lower = command.lower()
        if lower == "power on":
            if self.estop_pressed:
                return "Failed to execute: power on (emergency stop engaged)"
            if self.robot_mode in (RobotModeCode.POWER_OFF,):
                self._schedule_mode(RobotModeCode.IDLE)
            return "Powering on"
        if lower == "power off":
            self._end_program("power off")
            self.arm.halt()
            self.robot_mode, self.mode_target = RobotModeCode.POWER_OFF, None
            return "Powering off"
        if lower == "brake release":
            if self.robot_mode == RobotModeCode.POWER_OFF and not self.estop_pressed:
                self._schedule_mode(RobotModeCode.IDLE)
                self.mode_change_at = (self.mode_change_at or self.time_s) + self.config.power_on_s
                self.mode_target = RobotModeCode.RUNNING
            elif self.robot_mode == RobotModeCode.IDLE or self.mode_target == RobotModeCode.IDLE:
                self._schedule_mode(RobotModeCode.RUNNING, after=self.mode_change_at)
            return "Brake releasing"
        if lower == "unlock protective stop":
            if self.safety_mode != SafetyModeCode.PROTECTIVE_STOP:
                return "Protective stop releasing"
            since = self.time_s - (self.protective_stop_at or 0.0)
            if since < self.config.protective_stop_lockout_s:
                return (f"Cannot unlock protective stop until {self.config.protective_stop_lockout_s:g}s after occurrence. "
                        "Always inspect cause of protective stop before unlocking")
            self.safety_mode = SafetyModeCode.NORMAL
            self._event("protective stop unlocked")
            return "Protective stop releasing"
        if lower in ("close safety popup", "close popup"):
            return "closing safety popup" if "safety" in lower else "closing popup"
        if lower.startswith("popup"):
            return "showing popup"
        if lower == "restart safety":
            if self.safety_mode in (SafetyModeCode.FAULT, SafetyModeCode.VIOLATION):
                self.safety_mode, self.robot_mode = SafetyModeCode.NORMAL, RobotModeCode.POWER_OFF
            return "Restarting safety"
        if lower == "stop":
            self._end_program("dashboard stop")
            return "Stopped"
        if lower == "pause":
            return "Pausing program" if self.program_running else "Failed to execute: pause"
        if lower == "play":
            return "Failed to execute: play"  # no .urp programs in the emulator; upload scripts instead
        if lower.startswith("load "):
            return f"File not found: {command[5:]}"
        if lower == "running":
            return f"Program running: {'true' if self.program_running else 'false'}"
        if lower == "robotmode":
            return f"Robotmode: {self.robot_mode.name}"
        if lower == "safetymode":
            return f"Safetymode: {self.safety_mode.name}"
        if lower == "safetystatus":
            return f"Safetystatus: {self.safety_mode.name}"
        if lower == "programstate":
            return f"{'PLAYING' if self.program_running else 'STOPPED'} {self.program_name}"
        if lower == "get loaded program":
            return "No program loaded"
        if lower == "polyscopeversion":
            major, minor, bugfix, build = self.config.version
            return f"URSoftware {major}.{minor}.{bugfix}.{build} (Jan 01 2024)"
        if lower == "version":
            major, minor, bugfix, build = self.config.version
            return f"{major}.{minor}.{bugfix}.{build}"
        if lower == "is in remote control":
            return "true"
        if lower == "get robot model":
            return "UR5"
        if lower == "get serial number":
            return "20235500000"
        if lower == "isprogramsaved":
            return f"true {self.program_name}"
        if lower.startswith("addtolog"):
            return "Added log message"
        if lower == "get operational mode":
            return "NONE"
        if lower == "quit":
            return "Disconnected"
        if lower == "shutdown":
            return "Shutting down"
        return f"could not understand: '{command}'"

    def _schedule_mode(self, target: RobotModeCode, after: float | None = None) -> None:
        self.mode_target = target
        self.mode_change_at = (after if after is not None else self.time_s) + self.config.power_on_s

    # -- gripper -------------------------------------------------------------------------------
    def gripper_command(self, line: str) -> str:
        """One Robotiq URCap socket command: ``SET VAR VAL [VAR VAL ...]`` -> ``ack``; ``GET VAR``."""
        parts = line.split()
        if len(parts) >= 3 and parts[0].upper() == "SET" and len(parts) % 2 == 1:
            for name, value in zip(parts[1::2], parts[2::2], strict=True):
                try:
                    if not self.gripper.set(name.upper(), int(value)):
                        return "?"
                except ValueError:
                    return "?"
            return "ack"
        if len(parts) == 2 and parts[0].upper() == "GET":
            value = self.gripper.get(parts[1].upper())
            return "?" if value is None else f"{parts[1].upper()} {value}"
        return "?"

    # -- fault injection and inspection ------------------------------------------------------
    def status(self) -> dict[str, Any]:
        return {
            "q": [float(v) for v in self.arm.q],
            "qd": [float(v) for v in self.arm.qd],
            "mode": self.arm.mode,
            "robot_mode": self.robot_mode.name,
            "safety_mode": self.safety_mode.name,
            "program_running": self.program_running,
            "program": self.program_name,
            "rtde_sessions": len(self._rtde_sessions),
            "streaming": sum(1 for s in self._rtde_sessions if s.started and s.output_struct is not None),
            "time_s": self.time_s,
            "gripper_position": self.gripper.position,
            "gripper_obj": self.gripper.obj,
            "events": self.events[-30:],
        }

    def control(self, line: str) -> str:
        """Fault injection: one command per line (``help`` lists them)."""
        words = line.split()
        command, args = words[0].lower(), words[1:]
        if command in ("protective_stop", "pstop"):
            self.protective_stop(" ".join(args) or "injected")
        elif command in ("emergency_stop", "estop"):
            self.emergency_stop()
        elif command in ("release_emergency_stop", "release_estop"):
            self.release_emergency_stop()
        elif command in ("drop_sockets", "drop"):
            assert self._loop is not None
            self._loop.call_soon(self.drop_sockets)  # after this reply is written
        elif command == "stall":
            self.stall(float(args[0]) if args else 1.0)
        elif command == "forget_recipes":
            self.forget_recipes()
        elif command == "gripper_object":
            self.gripper.object_width_m = None if not args or args[0] == "none" else float(args[0])
        elif command == "status":
            return json.dumps(self.status())
        elif command == "help":
            return ("commands: protective_stop [reason] | emergency_stop | release_emergency_stop | drop_sockets | "
                    "stall SECONDS | forget_recipes | gripper_object WIDTH_M|none | status")
        else:
            return f"unknown command {command!r} (try help)"
        return "ok"


class EmulatorProcess:
    """An emulator in a child process (the ur-rtde client blocks the GIL, so tests use this)."""

    def __init__(self, process: Any, host: str, control_port: int) -> None:
        self.process, self.host, self.control_port = process, host, control_port

    def control(self, command: str, timeout_s: float = 5.0) -> str:
        """Send one fault-injection command; the emulator's reply line."""
        import socket

        with socket.create_connection((self.host, self.control_port), timeout=timeout_s) as sock:
            sock.sendall(command.encode() + b"\n")
            reply = b""
            while not reply.endswith(b"\n"):
                chunk = sock.recv(65536)
                if not chunk:
                    break
                reply += chunk
        return reply.decode().strip()

    def status(self) -> dict[str, Any]:
        return json.loads(self.control("status"))

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(5.0)
            except Exception:
                self.process.kill()
                self.process.wait(5.0)
        if self.process.stdout is not None:
            with contextlib.suppress(Exception):
                self.process.stdout.close()


def spawn_emulator(host: str, *extra: str, timeout_s: float = 20.0) -> EmulatorProcess:
    """Start ``python -m telepick.robot.ur_emulator --host HOST`` and wait until it serves."""
    import subprocess

    command = [sys.executable, "-m", "telepick.robot.ur_emulator", "--host", host, *extra]
    process = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + timeout_s
    assert process.stdout is not None
    line = ""
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if line.startswith("ready") or not line:
            break
    if not line.startswith("ready"):
        process.kill()
        process.wait()
        raise RuntimeError(f"the UR emulator did not start on {host} (exit {process.returncode})")
    control_port = 29990
    if "--control-port" in extra:
        control_port = int(extra[extra.index("--control-port") + 1])
    def drain() -> None:
        with contextlib.suppress(Exception):
            for _ in process.stdout:  # type: ignore[union-attr]
                pass

    threading.Thread(target=drain, daemon=True).start()
    return EmulatorProcess(process, host, control_port)


def _first_number(text: str, default: float) -> float:
    import re

    match = re.search(r"[-+]?\d*\.?\d+(?:[eE][-+]?\d+)?", text)
    return float(match.group(0)) if match else default


_DEFAULTS: dict[str, Any] = {
    "BOOL": False, "UINT8": 0, "UINT32": 0, "UINT64": 0, "INT32": 0, "DOUBLE": 0.0,
    "VECTOR3D": [0.0] * 3, "VECTOR6D": [0.0] * 6, "VECTOR6INT32": [0] * 6, "VECTOR6UINT32": [0] * 6,
}


def _codes(types: list[str]) -> list[str]:
    """One struct code per packed value of a recipe."""
    codes: list[str] = []
    for rtde_type in types:
        fmt = TYPE_FORMATS[rtde_type]
        codes.extend([fmt[-1]] * (int(fmt[:-1]) if len(fmt) > 1 else 1))
    return codes


def _coerce(codes: list[str], values: list[Any]) -> list[Any]:
    """Cast values to what the struct format wants (ints for integer fields)."""
    out: list[Any] = []
    for code, value in zip(codes, values, strict=True):
        if code == "d":
            out.append(float(value))
        elif code == "?":
            out.append(bool(value))
        else:
            out.append(int(value))
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``emulate-ur`` options (shared by the CLI and ``python -m``)."""
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--control-port", type=int, default=29990, help="fault-injection port (0 = none; default 29990)")
    parser.add_argument("--rate", type=float, default=500.0, help="control cycle in Hz (default 500, e-Series)")
    parser.add_argument("--power-off", action="store_true", help="start powered off (power on + brake release needed)")
    parser.add_argument("--pstop-lockout", type=float, default=5.0, help="seconds before a protective stop can be unlocked")
    parser.add_argument("--q", type=float, nargs=6, default=None, help="initial joint positions (rad)")


def config_from_args(args: argparse.Namespace) -> EmulatorConfig:
    return EmulatorConfig(
        host=args.host,
        control_port=args.control_port or None,
        rate_hz=args.rate,
        powered=not args.power_off,
        protective_stop_lockout_s=args.pstop_lockout,
        initial_q=tuple(args.q) if args.q else HOME_POSITIONS_RAD,
    )


def run_foreground(config: EmulatorConfig) -> int:
    """Serve until interrupted; stdin lines are fault-injection commands too."""
    emulator = URControllerEmulator(config)

    async def main_async() -> None:
        server = asyncio.create_task(emulator.serve())
        while not emulator._ready.is_set() and not server.done():
            await asyncio.sleep(0.01)
        if server.done():
            await server
        sys.stdout.write(f"ready {config.host}\n")
        sys.stdout.flush()
        loop = asyncio.get_running_loop()
        if sys.stdin is not None and not sys.stdin.closed:

            def on_stdin() -> None:
                line = sys.stdin.readline()
                if not line:
                    loop.remove_reader(sys.stdin)
                elif line.strip():
                    sys.stdout.write(emulator.control(line.strip()) + "\n")
                    sys.stdout.flush()

            with contextlib.suppress(Exception):
                loop.add_reader(sys.stdin, on_stdin)
        await server

    try:
        asyncio.run(main_async())
    except KeyboardInterrupt:
        pass
    except OSError as error:
        log.error("cannot serve on %s: %s", config.host, error)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m telepick.robot.ur_emulator``: the same as ``telepick emulate-ur``."""
    parser = argparse.ArgumentParser(prog="telepick emulate-ur", description=__doc__.splitlines()[0])
    add_arguments(parser)
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    return run_foreground(config_from_args(args))


if __name__ == "__main__":
    sys.exit(main())
