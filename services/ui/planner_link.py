"""How the console asks the planner for a pick or a place, whatever its messages are called.

The planner's request and progress models live in ``telepick.messages.planner`` (written with
the planner). Until their names are settled this module finds them by what they hold: the pick
request is the ``planner.*`` model with an ``instance_id`` field, the place request the one with
a target point (``target_m``, ``target`` or ``target_point_m``), the progress reply the one with
a ``state`` field. :func:`describe_reply` turns any reply into plain words and a fraction.
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass
from typing import Any

from telepick.errors import InputError
from telepick.messages import Message

__all__ = ["PlannerModels", "ProgressText", "describe_reply", "planner_models"]

_TARGET_FIELDS = ("target_m", "target_point_m", "target", "point_m", "target_point")


@dataclass(frozen=True)
class PlannerModels:
    """The planner's pick and place requests and its reply model."""

    pick: type[Message]
    place: type[Message]
    reply: type[Message]

    def pick_request(self, instance_id: str) -> Message:
        """The pick request for one detected instance."""
        return self.pick(stamp_nanos=time.time_ns(), instance_id=instance_id)

    def place_request(self, target_m: list[float], instance_id: str | None = None) -> Message:
        """The place request for a target point (metres, world frame)."""
        fields = self.place.model_fields
        values: dict[str, Any] = {"stamp_nanos": time.time_ns()}
        target = next(name for name in _TARGET_FIELDS if name in fields)
        values[target] = [float(v) for v in target_m]
        if instance_id is not None and "instance_id" in fields:
            values["instance_id"] = instance_id
        return self.place(**values)


def _planner_messages() -> list[type[Message]]:
    try:
        module = importlib.import_module("telepick.messages.planner")
    except ModuleNotFoundError:
        return []
    found = []
    for value in vars(module).values():
        if isinstance(value, type) and issubclass(value, Message) and value.schema_name.startswith("planner."):
            found.append(value)
    return found


def planner_models() -> PlannerModels:
    """The planner's models; InputError in plain words when they are not there yet."""
    models = _planner_messages()
    pick = [m for m in models if "instance_id" in m.model_fields and "pick" in m.__name__.lower()]
    place = [m for m in models if any(f in m.model_fields for f in _TARGET_FIELDS)]
    reply = [m for m in models if "state" in m.model_fields]
    if not (pick and place and reply):
        raise InputError("the planner is not built yet: Pick Up and Place need the planner service")
    return PlannerModels(pick[0], place[0], reply[0])


@dataclass(frozen=True)
class ProgressText:
    """One planner reply as the status panel shows it."""

    text: str
    fraction: float | None
    final: bool
    ok: bool


_FINAL_OK = {"succeeded", "done", "ok", "success"}
_FINAL_BAD = {"failed", "stopped", "refused", "error", "aborted"}


def describe_reply(reply: Message) -> ProgressText:
    """Plain words, a fraction (or None) and whether the reply ends the request."""
    state = str(getattr(reply, "state", "")).lower().rsplit(".", 1)[-1]
    step = str(getattr(reply, "step", "") or getattr(reply, "phase", "") or "")
    message = str(getattr(reply, "message", "") or getattr(reply, "reason", "") or "")
    fraction = getattr(reply, "fraction", None)
    words = " - ".join(part for part in (step.replace("_", " "), message) if part) or state
    return ProgressText(
        text=words,
        fraction=float(fraction) if isinstance(fraction, int | float) else None,
        final=state in _FINAL_OK | _FINAL_BAD,
        ok=state in _FINAL_OK,
    )
