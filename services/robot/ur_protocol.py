"""The UR controller's RTDE wire protocol (version 2) and ur-rtde's control-script conventions.

Written from Universal Robots' public RTDE guide and ur-rtde's public source, for the emulator
(:mod:`telepick.robot.ur_emulator`), which plays the controller's side.

RTDE (TCP port 30004): every package is ``uint16 size`` (header included, big-endian),
``uint8 type``, payload. The client negotiates the protocol version, asks the controller
version, sets up one output recipe (a frequency + variable names; the controller answers the
recipe id and each variable's type) and any number of input recipes, then sends START; from
then on the controller streams output data packages and the client writes input packages
(``uint8 recipe id`` + the values in the recipe's order).

ur-rtde's control script (uploaded to port 30003) reads a command number from input integer
register 0 (plus an offset of 0 or 24) and its arguments from input double registers; it answers
through output integer register 0: 1 = ready for a command, 2 = done with the command. The
client then writes command 0 (``NO_CMD``), and the script signals ready again. ``movej`` paths
are injected into the script text itself before an upload.
"""

from __future__ import annotations

import struct
from enum import IntEnum

__all__ = [
    "CMD",
    "DATA_PACKAGE",
    "GET_URCONTROL_VERSION",
    "HEADER",
    "INPUT_TYPES",
    "OUTPUT_TYPES",
    "PAUSE",
    "REALTIME_COMMANDS",
    "REQUEST_PROTOCOL_VERSION",
    "RobotModeCode",
    "RuntimeState",
    "SETUP_INPUTS",
    "SETUP_OUTPUTS",
    "START",
    "SafetyModeCode",
    "SafetyStatusBit",
    "TEXT_MESSAGE",
    "TYPE_FORMATS",
    "frame",
    "input_type",
    "output_type",
]

HEADER = struct.Struct(">HB")

REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
SETUP_OUTPUTS = ord("O")
SETUP_INPUTS = ord("I")
START = ord("S")
PAUSE = ord("P")

# RTDE type name -> struct format (big-endian, no header).
TYPE_FORMATS: dict[str, str] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}

_V6 = "VECTOR6D"
OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE",
    "target_q": _V6,
    "target_qd": _V6,
    "target_qdd": _V6,
    "target_current": _V6,
    "target_moment": _V6,
    "actual_q": _V6,
    "actual_qd": _V6,
    "actual_current": _V6,
    "actual_current_window": _V6,
    "actual_current_as_torque": _V6,
    "joint_control_output": _V6,
    "actual_TCP_pose": _V6,
    "actual_TCP_speed": _V6,
    "actual_TCP_force": _V6,
    "target_TCP_pose": _V6,
    "target_TCP_speed": _V6,
    "actual_digital_input_bits": "UINT64",
    "actual_digital_output_bits": "UINT64",
    "joint_temperatures": _V6,
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": _V6,
    "runtime_state": "UINT32",
    "elbow_position": "VECTOR3D",
    "elbow_velocity": "VECTOR3D",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32",
    "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE",
    "io_current": "DOUBLE",
    "euromap67_input_bits": "UINT32",
    "euromap67_output_bits": "UINT32",
    "euromap67_24V_voltage": "DOUBLE",
    "euromap67_24V_current": "DOUBLE",
    "tool_mode": "UINT32",
    "tool_analog_input_types": "UINT32",
    "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE",
    "tool_output_voltage": "INT32",
    "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE",
    "tcp_force_scalar": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "payload": "DOUBLE",
    "payload_cog": "VECTOR3D",
    "payload_inertia": _V6,
    "script_control_line": "UINT32",
    "ft_raw_wrench": _V6,
    "joint_position_deviation_ratio": "DOUBLE",
    "collision_detection_ratio": "DOUBLE",
    "time_scale_source": "UINT32",
    "tool_output_mode": "UINT8",
    "tool_digital_output0_mode": "UINT8",
    "tool_digital_output1_mode": "UINT8",
}

INPUT_TYPES: dict[str, str] = {
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8",
    "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": _V6,
}


def _register_type(name: str, prefix: str) -> str | None:
    """Type of ``<prefix>_{int,double,bit}_register_<n>`` names, else None."""
    for kind, rtde_type, low, high in (("int", "INT32", 0, 47), ("double", "DOUBLE", 0, 47), ("bit", "BOOL", 64, 127)):
        stem = f"{prefix}_{kind}_register_"
        if name.startswith(stem) and name[len(stem) :].isdigit():
            return rtde_type if low <= int(name[len(stem) :]) <= high else None
    return None


def output_type(name: str) -> str | None:
    """The RTDE type of an output variable (what a client may read), or None if unknown."""
    return OUTPUT_TYPES.get(name) or _register_type(name, "output") or _register_type(name, "input")


def input_type(name: str) -> str | None:
    """The RTDE type of an input variable (what a client may write), or None if unknown."""
    return INPUT_TYPES.get(name) or _register_type(name, "input")


def frame(kind: int, payload: bytes = b"") -> bytes:
    """One RTDE package: header + payload."""
    return HEADER.pack(HEADER.size + len(payload), kind) + payload


class CMD(IntEnum):
    """Command numbers of ur-rtde's control script (input integer register 0)."""

    NO_CMD = 0
    MOVEJ = 1
    MOVEJ_IK = 2
    MOVEL = 3
    MOVEL_FK = 4
    FORCE_MODE = 6
    FORCE_MODE_STOP = 7
    ZERO_FT_SENSOR = 8
    SPEEDJ = 9
    SPEEDL = 10
    SERVOJ = 11
    SERVOC = 12
    SPEED_STOP = 15
    SERVO_STOP = 16
    SET_PAYLOAD = 17
    TEACH_MODE = 18
    END_TEACH_MODE = 19
    SERVOL = 24
    GET_STEPTIME = 26
    GET_ACTUAL_JOINT_POSITIONS_HISTORY = 27
    GET_TARGET_WAYPOINT = 28
    SET_TCP = 29
    GET_INVERSE_KINEMATICS_ARGS = 30
    PROTECTIVE_STOP = 31
    STOPL = 33
    STOPJ = 34
    SET_WATCHDOG = 35
    IS_POSE_WITHIN_SAFETY_LIMITS = 36
    IS_JOINTS_WITHIN_SAFETY_LIMITS = 37
    GET_JOINT_TORQUES = 38
    GET_TCP_OFFSET = 40
    GET_FORWARD_KINEMATICS_DEFAULT = 43
    GET_FORWARD_KINEMATICS_ARGS = 44
    MOVE_PATH = 45
    GET_INVERSE_KINEMATICS_DEFAULT = 46
    IS_STEADY = 47
    WATCHDOG = 99
    STOP_SCRIPT = 255


# Commands the script processes every cycle without the ready/done handshake.
REALTIME_COMMANDS = frozenset({24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})
CONTROLLER_READY = 1
CONTROLLER_DONE = 2


class RobotModeCode(IntEnum):
    """``robot_mode`` as RTDE reports it."""

    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


class SafetyModeCode(IntEnum):
    """``safety_mode`` as RTDE reports it."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9


class SafetyStatusBit(IntEnum):
    """Bit numbers of ``safety_status_bits``."""

    NORMAL_MODE = 0
    REDUCED_MODE = 1
    PROTECTIVE_STOPPED = 2
    RECOVERY_MODE = 3
    SAFEGUARD_STOPPED = 4
    SYSTEM_EMERGENCY_STOPPED = 5
    ROBOT_EMERGENCY_STOPPED = 6
    EMERGENCY_STOPPED = 7
    VIOLATION = 8
    FAULT = 9
    STOPPED_DUE_TO_SAFETY = 10


class RuntimeState(IntEnum):
    """``runtime_state``: the program's state."""

    STOPPING = 0
    STOPPED = 1
    PLAYING = 2
    PAUSING = 3
    PAUSED = 4
    RESUMING = 5


ROBOT_STATUS_POWER_ON = 1 << 0
ROBOT_STATUS_PROGRAM_RUNNING = 1 << 1
