"""What went wrong with the UR controller, and the steps that bring it back, one at a time.

:func:`diagnose` reads a :class:`ControllerView` (what the driver last saw) and names the
:class:`Fault`; :func:`plan` lists the :class:`Step` s that fix it. The ``ur`` driver runs the
steps itself, publishing every one (a log record at WARNING, which the runtime forwards to
``log/robot``), so an operator sees "protective stop -> waiting 5 s -> unlocking -> re-uploading
the control script -> ready" instead of a robot that silently stopped answering.

| fault | steps |
|---|---|
| protective stop | wait (the controller refuses an unlock for 5 s), unlock, close popup, re-upload script, verify |
| emergency stop | wait for the button's release, close popup, power on, brake release, re-upload, verify |
| power off | power on, brake release, re-upload, verify |
| program stopped | re-upload, verify |
| stalled data | wait for data, else reconnect (recipes + script), verify |
| connection lost | reconnect (recipes + script), verify |
| worker died | restart the worker, reconnect, verify |
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from .ur_protocol import RobotModeCode, SafetyModeCode

__all__ = ["ControllerView", "Fault", "Step", "diagnose", "plan"]


class Fault(StrEnum):
    PROTECTIVE_STOP = "protective stop"
    EMERGENCY_STOP = "emergency stop"
    POWER_OFF = "power off"
    PROGRAM_STOPPED = "program stopped"
    STALLED = "stalled data"
    CONNECTION_LOST = "connection lost"
    WORKER_DIED = "worker died"


class Step(StrEnum):
    WAIT_LOCKOUT = "waiting out the protective-stop lockout"
    UNLOCK = "unlocking the protective stop"
    WAIT_RELEASE = "waiting for the emergency stop to be released"
    CLOSE_POPUP = "closing the safety popup"
    POWER_ON = "powering on"
    BRAKE_RELEASE = "releasing the brakes"
    WAIT_DATA = "waiting for the data to flow again"
    RESTART_WORKER = "restarting the RTDE worker"
    RECONNECT = "reconnecting RTDE (recipes and control script)"
    REUPLOAD = "re-uploading the control script"
    VERIFY = "verifying the controller"


@dataclass(frozen=True)
class ControllerView:
    """The driver's latest picture of the controller."""

    worker_alive: bool
    receive_connected: bool
    control_connected: bool
    age_s: float | None  # seconds since the controller's timestamp last advanced; None = no state
    robot_mode: int | None
    safety_mode: int | None
    program_running: bool


def diagnose(view: ControllerView, *, stale_after_s: float = 0.1) -> Fault | None:
    """The fault the view shows, most fundamental first; None when the controller is ready."""
    if not view.worker_alive:
        return Fault.WORKER_DIED
    if not view.receive_connected or view.age_s is None:
        return Fault.CONNECTION_LOST
    if view.age_s > stale_after_s:
        return Fault.STALLED
    if view.safety_mode in (SafetyModeCode.ROBOT_EMERGENCY_STOP, SafetyModeCode.SYSTEM_EMERGENCY_STOP):
        return Fault.EMERGENCY_STOP
    if view.safety_mode in (SafetyModeCode.PROTECTIVE_STOP, SafetyModeCode.SAFEGUARD_STOP):
        return Fault.PROTECTIVE_STOP
    if view.robot_mode is not None and view.robot_mode != RobotModeCode.RUNNING:
        return Fault.POWER_OFF
    if not view.control_connected:
        return Fault.CONNECTION_LOST
    if not view.program_running:
        return Fault.PROGRAM_STOPPED
    return None


def plan(fault: Fault) -> list[Step]:
    """The steps that bring the controller back from ``fault``."""
    return {
        Fault.PROTECTIVE_STOP: [Step.WAIT_LOCKOUT, Step.UNLOCK, Step.CLOSE_POPUP, Step.REUPLOAD, Step.VERIFY],
        Fault.EMERGENCY_STOP: [Step.WAIT_RELEASE, Step.CLOSE_POPUP, Step.POWER_ON, Step.BRAKE_RELEASE, Step.REUPLOAD, Step.VERIFY],
        Fault.POWER_OFF: [Step.POWER_ON, Step.BRAKE_RELEASE, Step.REUPLOAD, Step.VERIFY],
        Fault.PROGRAM_STOPPED: [Step.REUPLOAD, Step.VERIFY],
        Fault.STALLED: [Step.WAIT_DATA, Step.VERIFY],
        Fault.CONNECTION_LOST: [Step.RECONNECT, Step.VERIFY],
        Fault.WORKER_DIED: [Step.RESTART_WORKER, Step.RECONNECT, Step.VERIFY],
    }[fault]
