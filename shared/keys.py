"""Every key expression telepick uses, built in one place.

Grammar: ``telepick/<cell>/<service>/<stream>[/<instance>]``, ``/``-separated snake_case chunks,
no leading slash. Each service owns its prefix, which is also what access control keys on. A
subscriber widens a key with ``*`` (one chunk) or ``**`` (any number).
"""

from __future__ import annotations

import re

__all__ = [
    "ROOT",
    "SERVICES",
    "capture_rgbd",
    "detector_detections",
    "detector_initialize",
    "detector_share",
    "detector_worker",
    "fusion_cloud",
    "fusion_frame",
    "fusion_mesh",
    "fusion_reset",
    "health",
    "key",
    "log",
    "objectdb_change",
    "objectdb_delete",
    "objectdb_grasps",
    "objectdb_list",
    "objectdb_object",
    "planner_pick",
    "planner_place",
    "robot_execute",
    "robot_gripper",
    "robot_heartbeat",
    "robot_state",
    "robot_stop",
    "sim_world",
    "validate",
    "all_of_cell",
]

ROOT = "telepick"
SERVICES = ("capture", "fusion", "detector", "objectdb", "planner", "robot", "ui", "sim")

_CHUNK = re.compile(r"^(?:[a-z0-9][a-z0-9_.-]*|\*|\*\*)$")


def validate(chunk: str, what: str = "chunk") -> str:
    """Return ``chunk`` if it is a valid key chunk (or a wildcard), else raise ValueError."""
    if not _CHUNK.match(chunk):
        raise ValueError(f"invalid {what} {chunk!r}: use lower-case letters, digits, '_', '-', '.'")
    return chunk


def key(cell: str, service: str, stream: str, instance: str | None = None) -> str:
    """``telepick/<cell>/<service>/<stream>[/<instance>]``."""
    parts = [ROOT, validate(cell, "cell"), validate(service, "service"), validate(stream, "stream")]
    if instance is not None:
        parts.append(validate(instance, "instance"))
    return "/".join(parts)


def all_of_cell(cell: str) -> str:
    """Every key of one cell: what a recorder or a console subscribes to."""
    return f"{ROOT}/{validate(cell, 'cell')}/**"


# capture
def capture_rgbd(cell: str, camera: str = "*") -> str:
    return key(cell, "capture", "rgbd", camera)


# fusion
def fusion_frame(cell: str) -> str:
    return key(cell, "fusion", "frame")


def fusion_cloud(cell: str) -> str:
    return key(cell, "fusion", "cloud")


def fusion_mesh(cell: str) -> str:
    return key(cell, "fusion", "mesh")


def fusion_reset(cell: str) -> str:
    return key(cell, "fusion", "reset")


# detector
def detector_detections(cell: str) -> str:
    return key(cell, "detector", "detections")


def detector_initialize(cell: str) -> str:
    return key(cell, "detector", "initialize")


def detector_worker(cell: str, instance: str = "*") -> str:
    """Liveliness of a detector instance that takes shares of a request (``*``: all)."""
    return key(cell, "detector", "worker", instance)


def detector_share(cell: str, instance: str) -> str:
    """The queryable of one detector instance's share of a request."""
    return key(cell, "detector", "share", instance)


# objectdb
def objectdb_object(cell: str, name: str = "*") -> str:
    return key(cell, "objectdb", "objects", name)


def objectdb_change(cell: str) -> str:
    return key(cell, "objectdb", "change")


def objectdb_list(cell: str) -> str:
    return key(cell, "objectdb", "list")


def objectdb_delete(cell: str, name: str = "*") -> str:
    return key(cell, "objectdb", "delete", name)


def objectdb_grasps(cell: str, name: str = "*") -> str:
    return key(cell, "objectdb", "grasps", name)


# planner
def planner_pick(cell: str) -> str:
    return key(cell, "planner", "pick")


def planner_place(cell: str) -> str:
    return key(cell, "planner", "place")


# robot
def robot_state(cell: str) -> str:
    return key(cell, "robot", "state")


def robot_execute(cell: str) -> str:
    return key(cell, "robot", "execute")


def robot_stop(cell: str) -> str:
    return key(cell, "robot", "stop")


def robot_gripper(cell: str) -> str:
    return key(cell, "robot", "gripper")


def robot_heartbeat(cell: str) -> str:
    """Commanding clients' heartbeats, watched by the robot's supervision."""
    return key(cell, "robot", "heartbeat")


# the digital twin's world state (owned by the robot service's sim driver)
def sim_world(cell: str) -> str:
    return key(cell, "sim", "world")


# system
def health(cell: str, service: str = "*") -> str:
    return key(cell, "health", validate(service, "service"))


def log(cell: str, service: str = "*") -> str:
    return key(cell, "log", validate(service, "service"))
