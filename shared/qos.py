"""Quality of service per stream, written down once.

Zenoh's default for a put is ``CongestionControl.DROP``: when a link's queue is full the sample
is thrown away without a word, which under load loses large RGB-D frames first (``telepick bench
bus`` shows it: the ``raw_default_qos`` case). So every stream here says what it needs:

| stream class | examples | congestion | priority | receive queue |
|---|---|---|---|---|
| ``COMMAND`` | robot stop, execute, gripper | block | real-time, express | keep all |
| ``STATE`` | robot state, sim world | drop (a newer one follows) | data-high | newest 1 |
| ``SENSOR`` | RGB-D frames | block (never lose a frame on the wire) | data | newest 4, drops counted |
| ``BULK`` | model cloud, mesh, detections | block | data-low | newest 2 |
| ``EVENT`` | frame stats, logs, object changes | block | data | keep all |

A receiver that cannot keep up with a sensor stream skips to the newest frame and counts every
frame it skipped (reported in its Health); nothing is dropped silently.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

__all__ = ["BULK", "COMMAND", "EVENT", "QueuePolicy", "Qos", "SENSOR", "STATE", "qos_for_key"]


class QueuePolicy(StrEnum):
    """What a receive queue does when it is full."""

    KEEP_NEWEST = "keep_newest"  # drop the oldest item (sensor streams)
    KEEP_ALL = "keep_all"  # never drop; the queue is large and overflow is an error (commands)


@dataclass(frozen=True, slots=True)
class Qos:
    """How one stream travels and is queued on arrival."""

    block_when_congested: bool
    priority: str  # a zenoh.Priority member name
    express: bool
    queue: QueuePolicy
    depth: int


COMMAND = Qos(True, "REAL_TIME", True, QueuePolicy.KEEP_ALL, 1024)
STATE = Qos(False, "DATA_HIGH", True, QueuePolicy.KEEP_NEWEST, 1)
SENSOR = Qos(True, "DATA", False, QueuePolicy.KEEP_NEWEST, 4)
BULK = Qos(True, "DATA_LOW", False, QueuePolicy.KEEP_NEWEST, 2)
EVENT = Qos(True, "DATA", False, QueuePolicy.KEEP_ALL, 4096)

# By the stream chunk of a key (telepick/<cell>/<service>/<stream>/...).
_BY_STREAM: dict[str, Qos] = {
    "stop": COMMAND,
    "execute": COMMAND,
    "gripper": COMMAND,
    "heartbeat": COMMAND,
    "pick": COMMAND,
    "place": COMMAND,
    "reset": COMMAND,
    "state": STATE,
    "world": STATE,
    "rgbd": SENSOR,
    "cloud": BULK,
    "mesh": BULK,
    "detections": BULK,
}


def qos_for_key(key_expr: str) -> Qos:
    """The QoS of the stream a key belongs to (EVENT for anything not listed)."""
    parts = key_expr.split("/")
    if len(parts) >= 4 and parts[0] == "telepick":
        if parts[2] in ("health", "log"):
            return EVENT
        return _BY_STREAM.get(parts[3], EVENT)
    return EVENT
