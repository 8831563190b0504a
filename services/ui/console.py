"""The console's bus side: what it watches, what it remembers, what the operator's buttons do.

One :class:`Console` per ui service. It subscribes to the streams an operator needs (model cloud
and mesh, per-frame fusion stats, detections, robot state, the twin's world, health, logs), keeps
the latest of each, and hands every connected page an :class:`Outbox` of JSON messages and
binary geometry frames (:mod:`telepick.ui.display`). The page's commands (``scan``,
``initialize``, ``reconstruct``, ``select``, ``pick``, ``place``, ``stop``) become bus queries
and publications; one long task runs at a time and reports its progress at least four times a
second, and Stop publishes ``robot/stop`` at once, whatever runs.

Nothing here knows HTTP: :mod:`telepick.ui.web` connects pages to it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from telepick import keys
from telepick.bus import Bus
from telepick.errors import InputError, QueryError, TelepickError
from telepick.messages import (
    Detections,
    FrameStats,
    Health,
    JointState,
    LogEvent,
    Mesh,
    ObjectTemplate,
    PointCloud,
    StopCommand,
    World,
)
from telepick.messages.detector import DetectRequest
from telepick.messages.objectdb import ObjectChange
from telepick.messages.planner import PickRequest, PlaceRequest, PlanProgress
from telepick.messages.robot_sim import ExecuteProgress

from .config import UiSettings
from .display import decimate_cloud, decimate_mesh, pack_frame

__all__ = ["Console", "Outbox", "plain_error"]

log = logging.getLogger("telepick.ui")

# Instance colours of the right view (and the pick list), as CSS hex.
PALETTE = ["#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#bfef45", "#9a6324", "#469990"]
_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,128}$")
TEMPLATE_POINTS = 20_000


def plain_error(error: BaseException) -> str:
    """An error as an operator reads it: no key expressions, no exception class names."""
    text = str(error) or type(error).__name__
    text = re.sub(r"^telepick/[^:\s]+:\s*", "", text)  # the query's key
    text = text.removeprefix("internal error: ")
    return text[:1].upper() + text[1:]


class Outbox:
    """What one page has yet to receive: frames of a kind coalesce, events queue (bounded)."""

    def __init__(self, depth: int = 500) -> None:
        self._latest: dict[str, str | bytes] = {}
        self._queue: deque[str | bytes] = deque(maxlen=depth)
        self._ready = asyncio.Event()
        self.closed = False

    def put(self, item: str | bytes, *, coalesce: str | None = None) -> None:
        """Queue ``item``; with ``coalesce`` an older unsent item of that kind is replaced."""
        if self.closed:
            return
        if coalesce is None:
            self._queue.append(item)
        else:
            self._latest[coalesce] = item
        self._ready.set()

    async def get(self) -> str | bytes:
        """The next item: queued events first, then the latest coalesced frames."""
        while True:
            if self._queue:
                return self._queue.popleft()
            if self._latest:
                kind = next(iter(self._latest))
                return self._latest.pop(kind)
            if self.closed:
                raise ConnectionError("outbox closed")
            self._ready.clear()
            await self._ready.wait()

    def close(self) -> None:
        self.closed = True
        self._ready.set()


@dataclass
class _Task:
    """The operator's request now running."""

    name: str
    text: str
    started: float = field(default_factory=time.monotonic)
    fraction: float | None = None
    job: asyncio.Task[None] | None = None

    def as_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "text": self.text,
            "fraction": self.fraction,
            "elapsed_s": round(time.monotonic() - self.started, 1),
        }


def _json(payload: dict[str, Any]) -> str:
    import json

    return json.dumps(payload, separators=(",", ":"))


def _matrix(value: Any) -> list[float]:
    """A 4x4 pose as 16 numbers, row-major (the page transposes for three.js)."""
    return [float(v) for v in np.asarray(value, dtype=np.float64).reshape(16)]


class Console:
    """The console's state and actions on one bus; see the module docstring."""

    def __init__(self, settings: UiSettings, bus: Bus) -> None:
        self.settings = settings
        self.bus = bus
        self.cell = bus.cell
        self.outboxes: set[Outbox] = set()
        # latest state
        self.cloud: PointCloud | None = None
        self.cloud_frame: bytes | None = None
        self.cloud_seq = 0
        self.cloud_times: dict[int, tuple[int, int]] = {}  # seq -> (bus stamp, arrival), ns
        self.mesh_frame: bytes | None = None
        self.mesh_triangles = 0
        self.mesh_stamp = -1
        self.mesh_shown = asyncio.Event()  # set by every new mesh (reply or publication)
        self.detections: Detections | None = None
        self.templates: dict[str, bytes] = {}
        self.template_requests: set[str] = set()
        self.joint_state: JointState | None = None
        self.world: World | None = None
        self.world_from_base = np.asarray(settings.world_from_base, dtype=np.float64)
        self.frames: deque[tuple[float, FrameStats]] = deque(maxlen=400)
        self.alive: dict[str, bool] = {name: False for name in settings.watched_services}
        self.health: dict[str, Health] = {}
        self.activity: deque[dict[str, Any]] = deque(maxlen=settings.display.log_lines)
        self.task: _Task | None = None
        self.planner_text = "idle"
        self.place_target: list[float] | None = None
        self.picked: str | None = None
        self.latencies_ms: deque[tuple[int, float, float]] = deque(maxlen=1000)
        self.displayed: asyncio.Event = asyncio.Event()
        self._repeats: dict[tuple[str, str], float] = {}

    # -- pages ------------------------------------------------------------------------------
    def attach(self) -> Outbox:
        """A new page: its outbox, primed with everything it needs to draw the cell now."""
        box = Outbox()
        self.outboxes.add(box)
        box.put(_json({"type": "hello", "cell": self.cell, "palette": PALETTE, "max_points": self.settings.display.max_points}))
        for entry in self.activity:
            box.put(_json(entry))
        for frame in self.templates.values():
            box.put(frame)
        if self.cloud_frame is not None:
            box.put(self.cloud_frame, coalesce="cloud")
        if self.mesh_frame is not None:
            box.put(self.mesh_frame, coalesce="mesh")
        if self.world is not None:
            box.put(self._world_json(), coalesce="world")
        if self.detections is not None:
            box.put(self._detections_json(), coalesce="detections")
        if self.joint_state is not None:
            box.put(self._robot_json(self.joint_state), coalesce="robot")
        box.put(self._status_json(), coalesce="status")
        return box

    def detach(self, box: Outbox) -> None:
        box.close()
        self.outboxes.discard(box)

    def broadcast(self, item: str | bytes, *, coalesce: str | None = None) -> None:
        for box in list(self.outboxes):
            box.put(item, coalesce=coalesce)

    def say(self, text: str, level: str = "info", source: str = "ui") -> None:
        """A line in every page's activity log (and the ui's own log)."""
        entry = {"type": "log", "level": level, "source": source, "text": text, "time": time.time()}
        self.activity.append(entry)
        self.broadcast(_json(entry))
        if source == "ui":
            log.log(logging.WARNING if level == "error" else logging.INFO, "%s", text)

    # -- bus side ---------------------------------------------------------------------------
    async def run(self) -> None:
        """Watch the bus until cancelled."""
        loops: list[Callable[[], Awaitable[None]]] = [
            self._clouds, self._meshes, self._frames, self._detections, self._robot,
            self._world, self._liveliness, self._health, self._logs, self._changes, self._status_loop,
        ]  # fmt: skip
        async with asyncio.TaskGroup() as group:
            for loop in loops:
                group.create_task(self._guarded(loop), name=f"ui.{loop.__name__}")
            group.create_task(self._late_join(), name="ui.late_join")

    async def _guarded(self, loop: Callable[[], Awaitable[None]]) -> None:
        while True:
            try:
                await loop()
                return
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("%s failed; starting it again", loop.__name__)
                await asyncio.sleep(1.0)

    async def _late_join(self) -> None:
        """Ask for what was published before the console started: model and detections."""
        await asyncio.sleep(0.5)
        with contextlib.suppress(TelepickError, TimeoutError):
            if self.cloud is None:
                async for cloud in self.bus.query(keys.fusion_cloud(self.cell), PointCloud, timeout_s=10.0):
                    if len(cloud.points) and self.cloud is None:
                        self.on_cloud(cloud)
                    break
        with contextlib.suppress(TelepickError, TimeoutError):
            if self.detections is None:
                async for found in self.bus.query(keys.detector_detections(self.cell), Detections, timeout_s=5.0):
                    self.on_detections(found)
                    break

    def on_cloud(self, cloud: PointCloud) -> None:
        """A new model: decimate, pack, send (the newest replaces an unsent older one)."""
        received = time.time_ns()
        self.cloud = cloud
        self.cloud_seq += 1
        shown = decimate_cloud(cloud.points, cloud.colours, self.settings.display.max_points, shuffle=True)
        header = {
            "type": "cloud", "seq": self.cloud_seq, "stamp_nanos": cloud.stamp_nanos,
            "total": shown.total, "shown": len(shown.points),
        }  # fmt: skip
        self.cloud_frame = pack_frame(header, {"points": shown.points, "colours": shown.colours})
        self.cloud_times[self.cloud_seq] = (cloud.stamp_nanos, received)
        while len(self.cloud_times) > 64:
            self.cloud_times.pop(next(iter(self.cloud_times)))
        self.broadcast(self.cloud_frame, coalesce="cloud")

    def on_mesh(self, mesh: Mesh) -> None:
        if mesh.stamp_nanos == self.mesh_stamp:
            return  # the query's reply and the publication are the same mesh
        self.mesh_stamp = mesh.stamp_nanos
        shown = decimate_mesh(mesh.vertices, mesh.triangles, mesh.vertex_colours, self.settings.display.max_triangles)
        self.mesh_triangles = shown.total_triangles
        header = {"type": "mesh", "stamp_nanos": mesh.stamp_nanos, "total": shown.total_triangles, "shown": len(shown.triangles)}
        self.mesh_frame = pack_frame(
            header, {"vertices": shown.vertices, "triangles": shown.triangles, "colours": shown.colours}
        )
        self.broadcast(self.mesh_frame, coalesce="mesh")
        self.mesh_shown.set()

    def on_detections(self, found: Detections) -> None:
        self.detections = found
        for name in {d.name for d in found.detections}:
            if name not in self.templates and name not in self.template_requests:
                self.template_requests.add(name)
                asyncio.get_running_loop().create_task(self._fetch_template(name))
        self.broadcast(self._detections_json(), coalesce="detections")

    async def _fetch_template(self, name: str) -> None:
        try:
            async for template in self.bus.query(
                keys.objectdb_object(self.cell, name), ObjectTemplate, timeout_s=self.settings.tasks.objectdb_timeout_s
            ):
                self.templates[name] = self._template_frame(template)
                self.broadcast(self.templates[name])
                return
            log.warning("the object library has no template %s", name)
        except TelepickError as error:
            log.warning("template %s: %s", name, error)
        finally:
            self.template_requests.discard(name)

    @staticmethod
    def _template_frame(template: ObjectTemplate) -> bytes:
        shown = decimate_cloud(template.points, template.colours, TEMPLATE_POINTS)
        arrays: dict[str, np.ndarray] = {"points": shown.points}
        if template.mesh_vertices is not None and template.mesh_triangles is not None:
            arrays["vertices"] = np.asarray(template.mesh_vertices, dtype=np.float32)
            arrays["triangles"] = np.asarray(template.mesh_triangles, dtype=np.uint32)
        header = {"type": "template", "name": template.name, "version": template.version,
                  "material": template.material, "colour": template.colour}  # fmt: skip
        return pack_frame(header, arrays)

    async def _clouds(self) -> None:
        async for cloud in self.bus.subscribe(keys.fusion_cloud(self.cell), PointCloud):
            self.on_cloud(cloud)

    async def _meshes(self) -> None:
        async for mesh in self.bus.subscribe(keys.fusion_mesh(self.cell), Mesh):
            self.on_mesh(mesh)

    async def _frames(self) -> None:
        async for stats in self.bus.subscribe(keys.fusion_frame(self.cell), FrameStats):
            self.frames.append((time.monotonic(), stats))

    async def _detections(self) -> None:
        async for found in self.bus.subscribe(keys.detector_detections(self.cell), Detections):
            self.on_detections(found)

    async def _robot(self) -> None:
        period = 1.0 / self.settings.display.robot_rate_hz
        last = 0.0
        async for state in self.bus.subscribe(keys.robot_state(self.cell), JointState):
            self.joint_state = state
            now = time.monotonic()
            if now - last >= period:
                last = now
                self.broadcast(self._robot_json(state), coalesce="robot")

    async def _world(self) -> None:
        last = 0.0
        async for world in self.bus.subscribe(keys.sim_world(self.cell), World):
            changed = self.world is None or world.version != self.world.version or world.holding != self.world.holding
            self.world = world
            self.world_from_base = np.asarray(world.world_from_base, dtype=np.float64)
            now = time.monotonic()
            if changed or now - last >= 0.2:
                last = now
                self.broadcast(self._world_json(), coalesce="world")

    async def _liveliness(self) -> None:
        async for change in self.bus.watch_liveliness(keys.health(self.cell, "*")):
            name = change.key.rsplit("/", 1)[-1]
            before = self.alive.get(name)
            self.alive[name] = change.alive
            if name in self.settings.watched_services and before != change.alive and name != "ui":
                if change.alive:
                    self.say(f"The {name} service is up.", source=name)
                elif before:
                    self.say(f"The {name} service stopped answering.", "error", source=name)

    async def _health(self) -> None:
        async for health in self.bus.subscribe(keys.health(self.cell, "*"), Health):
            self.health[health.service] = health

    async def _logs(self) -> None:
        async for event in self.bus.subscribe(keys.log(self.cell, "*"), LogEvent):
            if event.service == "ui" or event.level not in ("WARNING", "ERROR", "CRITICAL"):
                continue
            # The same warning with other numbers, again within 10 s, is not news.
            shape = (event.service, re.sub(r"\d+(\.\d+)?", "#", event.message))
            now = time.monotonic()
            if now - self._repeats.get(shape, -1e9) < 10.0:
                continue
            self._repeats[shape] = now
            self.say(event.message, "error" if event.level != "WARNING" else "warning", source=event.service)

    async def _changes(self) -> None:
        async for change in self.bus.subscribe(keys.objectdb_change(self.cell), ObjectChange):
            self.templates.pop(change.name, None)

    async def _status_loop(self) -> None:
        period = 1.0 / self.settings.display.status_rate_hz
        while True:
            self.broadcast(self._status_json(), coalesce="status")
            await asyncio.sleep(period)

    # -- messages to the page ---------------------------------------------------------------
    def _robot_json(self, state: JointState) -> str:
        world_from_tcp = self.world_from_base @ np.asarray(state.base_from_tcp)
        return _json({
            "type": "robot",
            "names": list(state.joint_names),
            "q": [float(v) for v in state.positions_rad],
            "gripper_width_m": state.gripper_width_m,
            "holding": state.gripper_holding,
            "world_from_base": _matrix(self.world_from_base),
            "world_from_tcp": _matrix(world_from_tcp),
        })  # fmt: skip

    def _world_json(self) -> str:
        world = self.world
        assert world is not None
        bodies = [
            {
                "name": b.name,
                "mesh": b.mesh,
                "box": None if b.box_size_m is None else [float(v) for v in b.box_size_m],
                "pose": _matrix(b.world_from_body),
                "colour": list(b.colour_rgb),
                "static": b.static,
            }
            for b in world.bodies
        ]
        return _json({"type": "world", "version": world.version, "holding": world.holding, "bodies": bodies})

    def _moved(self, instance_id: str, world_from_object: np.ndarray) -> None:
        """The right view follows a placed object: its instance at the pose it was set down."""
        if self.detections is None:
            return
        moved = []
        for d in self.detections.detections:
            if d.instance_id == instance_id:
                step = world_from_object @ np.linalg.inv(np.asarray(d.world_from_object))
                lo, hi = np.asarray(d.bbox_min_m), np.asarray(d.bbox_max_m)
                corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
                corners = corners @ step[:3, :3].T + step[:3, 3]
                d = d.model_copy(update={
                    "world_from_object": world_from_object, "bbox_min_m": corners.min(axis=0), "bbox_max_m": corners.max(axis=0),
                })  # fmt: skip
            moved.append(d)
        self.on_detections(self.detections.model_copy(update={"detections": moved}))

    def _detections_json(self) -> str:
        found = self.detections
        assert found is not None
        items = [
            {
                "id": d.instance_id,
                "name": d.name,
                "pose": _matrix(d.world_from_object),
                "score": round(float(d.score), 3),
                "fitness": round(float(d.fitness), 3),
                "rmse_mm": round(float(d.rmse_m) * 1000, 2),
                "bbox_min": [float(v) for v in d.bbox_min_m],
                "bbox_max": [float(v) for v in d.bbox_max_m],
                "colour": PALETTE[i % len(PALETTE)],
            }
            for i, d in enumerate(found.detections)
        ]
        return _json({"type": "detections", "stamp_nanos": found.stamp_nanos, "items": items})

    def fusion_summary(self) -> dict[str, Any]:
        """Fusion rate over the last 5 s and the latest frame's registration quality."""
        now = time.monotonic()
        recent = [(t, s) for t, s in self.frames if now - t <= 5.0]
        rate = 0.0
        if len(recent) >= 2:
            rate = (len(recent) - 1) / max(recent[-1][0] - recent[0][0], 1e-3)
        elif len(recent) == 1:
            rate = 1.0 / 5.0
        if not self.frames:
            return {"rate_hz": 0.0, "frames": 0}
        last = self.frames[-1][1]
        ok = [s for _, s in recent if s.ok]
        return {
            "rate_hz": round(rate, 2),
            "frames": len(self.frames),
            "ok": last.ok,
            "reason": last.reason,
            "path": last.path,
            "fitness": round(last.fitness, 3),
            "rmse_mm": round(last.inlier_rmse_m * 1000, 2),
            "model_points": last.model_points,
            "rejected_recent": len(recent) - len(ok),
            "duration_ms": round(last.duration_ms, 1),
        }

    def _status_json(self) -> str:
        state = self.joint_state
        robot = None
        if state is not None:
            robot = {
                "mode": str(state.robot_mode.value),
                "safety": str(state.safety_status.value),
                "gripper_mm": round(state.gripper_width_m * 1000, 1),
                "holding": state.gripper_holding,
                "moving": bool(np.max(np.abs(state.velocities_rad_s), initial=0.0) > 1e-3),
            }
        services = {}
        for name in self.settings.watched_services:
            health = self.health.get(name)
            services[name] = {
                "alive": bool(self.alive.get(name)),
                "state": health.state.value if health is not None else "",
                "uptime_s": round(health.uptime_s) if health is not None else None,
            }
        return _json({
            "type": "status",
            "task": self.task.as_json() if self.task else None,
            "fusion": self.fusion_summary(),
            "robot": robot,
            "planner": self.planner_text,
            "services": services,
            "model": {
                "points": len(self.cloud.points) if self.cloud is not None else 0,
                "mesh_triangles": self.mesh_triangles,
            },
            "detections": len(self.detections.detections) if self.detections else 0,
            "place_target": self.place_target,
        })  # fmt: skip

    # -- operator commands ------------------------------------------------------------------
    async def handle(self, command: dict[str, Any]) -> None:
        """One command from a page; errors become plain words in the activity log."""
        name = str(command.get("cmd", ""))
        if name == "stop":
            self.stop("operator pressed Stop")
            return
        if name == "displayed":
            self._displayed(command)
            return
        if name == "target":
            self.set_target(command.get("point"))
            return
        actions: dict[str, tuple[str, Callable[[dict[str, Any]], Awaitable[None]]]] = {
            "scan": ("Scan", self._scan),
            "initialize": ("Initialization", self._initialize),
            "reconstruct": ("Reconstruction", self._reconstruct),
            "select": ("Select", self._select),
            "pick": ("Pick Up", self._pick),
            "place": ("Place", self._place),
        }
        if name not in actions:
            self.say(f"Unknown command {name!r} from the page.", "error")
            return
        label, action = actions[name]
        if self.task is not None:
            self.say(f"{label} waits: {self.task.name} is still running (Stop ends it).", "warning")
            return
        self.task = _Task(label, f"{label}: starting")
        self.task.job = asyncio.current_task()
        self.broadcast(self._status_json(), coalesce="status")
        try:
            await action(command)
        except asyncio.CancelledError:
            self.say(f"{label} was stopped.", "warning")
        except (TelepickError, ValueError) as error:
            self.say(f"{label} failed: {plain_error(error)}", "error")
        except Exception as error:  # never let a page's request take the console down
            log.exception("%s failed", label)
            self.say(f"{label} failed: {plain_error(error)}", "error")
        finally:
            self.task = None
            self.broadcast(self._status_json(), coalesce="status")

    def stop(self, reason: str) -> None:
        """Publish ``robot/stop`` now, then end whatever the console is running."""
        self.bus.publish(keys.robot_stop(self.cell), StopCommand(stamp_nanos=time.time_ns(), reason=reason))
        self.say("Stop sent to the robot.", "warning")
        task = self.task
        if task is not None and task.job is not None and not task.job.done():
            task.job.cancel()

    def set_target(self, point: Any) -> None:
        try:
            target = [float(v) for v in point]
            if len(target) != 3 or not all(np.isfinite(target)):
                raise ValueError
        except (TypeError, ValueError):
            self.say("The place target must be a point on a surface of the model.", "error")
            return
        self.place_target = target
        self.broadcast(self._status_json(), coalesce="status")

    def _displayed(self, command: dict[str, Any]) -> None:
        """The page drew a model: record ``(seq, bus stamp -> drawn, arrival -> drawn)`` in ms."""
        now = time.time_ns()
        times = self.cloud_times.get(int(command.get("seq", -1)))
        if command.get("kind") == "cloud" and times is not None:
            stamp, received = times
            self.latencies_ms.append((int(command["seq"]), (now - stamp) / 1e6, (now - received) / 1e6))
        self.displayed.set()

    def _progress(self, text: str, fraction: float | None = None) -> None:
        if self.task is not None:
            self.task.text = text
            self.task.fraction = fraction
        self.broadcast(self._status_json(), coalesce="status")

    def _not_running(self, service: str) -> str | None:
        if not self.alive.get(service, False):
            return f"the {service} service is not running"
        return None

    async def _scan(self, command: dict[str, Any]) -> None:
        problem = self._not_running("robot")
        if problem:
            raise InputError(problem)
        try:
            from telepick.robot.cli import run_scan
        except ImportError as error:
            raise InputError(f"Scan needs the robot package's scan planner ({error.name} is missing)") from error
        if self.settings.tasks.scan_resets_model:
            self._progress("Scan: starting a fresh model")
            with contextlib.suppress(QueryError, TimeoutError):
                async for _ in self.bus.query(keys.fusion_reset(self.cell), PointCloud, timeout_s=10.0):
                    break
            self.mesh_frame, self.mesh_triangles = None, 0
            self.broadcast(_json({"type": "mesh_clear"}))
        frames_before = len(self.frames)
        self._progress("Scan: the robot starts its scan path", 0.0)
        self.say("Scan started: the robot drives its scan path; the model grows as frames are fused.")

        def on_progress(reply: ExecuteProgress) -> None:
            fused = len(self.frames) - frames_before
            self._progress(f"Scan: {reply.fraction * 100:.0f} % of the path, {max(fused, 0)} frames fused", reply.fraction)

        last = await run_scan(self.bus, speed=self.settings.tasks.scan_speed, on_progress=on_progress)
        self.say(f"Scan done in {last.time_from_start_s:.0f} s; the model has {len(self.cloud.points) if self.cloud else 0} points.")

    async def _timed(self, text: str, work: Awaitable[Any]) -> Any:
        """Run ``work`` and show the elapsed time meanwhile (for requests without progress)."""
        job = asyncio.ensure_future(work)
        started = time.monotonic()
        try:
            while not job.done():
                self._progress(f"{text} ({time.monotonic() - started:.0f} s)")
                await asyncio.wait({job}, timeout=0.25)
            return job.result()
        finally:
            job.cancel()

    async def _first_reply(self, selector: str, model: type[Any], timeout_s: float, payload: Any = None) -> Any:
        """The first reply to a query, None if none came; a timeout in plain words."""
        try:
            async for reply in self.bus.query(selector, model, payload=payload, timeout_s=timeout_s):
                return reply
        except QueryError as error:
            if str(error).rstrip().endswith("Timeout"):
                service = selector.split("/")[2] if selector.count("/") >= 2 else "the service"
                raise InputError(f"the {service} service gave no answer within {timeout_s:.0f} s") from error
            raise
        return None

    async def _reconstruct(self, command: dict[str, Any]) -> None:
        problem = self._not_running("fusion")
        if problem:
            raise InputError(problem)
        timeout_s = self.settings.tasks.reconstruct_timeout_s
        started = time.monotonic()
        self.mesh_shown.clear()
        text = "Reconstruction: Screened Poisson on the model"
        mesh = await self._timed(text, self._first_reply(keys.fusion_mesh(self.cell), Mesh, timeout_s))
        if mesh is not None:
            self.on_mesh(mesh)
        else:
            # A reply is lost with the link it was to come back on (a reconnection); fusion also
            # publishes the mesh, and the subscription outlives the link.
            left_s = max(timeout_s - (time.monotonic() - started), 0.0)
            with contextlib.suppress(TimeoutError):
                await self._timed(text, asyncio.wait_for(self.mesh_shown.wait(), left_s))
            if not self.mesh_shown.is_set():
                raise InputError("fusion did not answer in time")
            log.warning("the mesh query ended with no reply; the published mesh came")
        self.say(f"Reconstruction done: a mesh of {self.mesh_triangles} triangles.")

    async def _initialize(self, command: dict[str, Any]) -> None:
        problem = self._not_running("detector")
        if problem:
            raise InputError(problem)
        found = await self._timed(
            "Initialization: searching the model for the library's templates",
            self._first_reply(
                keys.detector_initialize(self.cell), Detections, self.settings.tasks.initialize_timeout_s,
                payload=DetectRequest(stamp_nanos=time.time_ns()),
            ),
        )  # fmt: skip
        if found is None:
            raise InputError("the detector did not answer in time")
        self.on_detections(found)
        names = ", ".join(d.instance_id for d in found.detections) or "none"
        self.say(f"Initialization found {len(found.detections)} instance(s): {names}.")

    async def _select(self, command: dict[str, Any]) -> None:
        name = str(command.get("name", "")).strip()
        if not _NAME.match(name):
            raise InputError("a template name uses letters, digits, '_', '-' or '.' only (no spaces)")
        if self.cloud is None or len(self.cloud.points) == 0:
            raise InputError("there is no model to select from yet: press Scan first")
        problem = self._not_running("objectdb")
        if problem:
            raise InputError(problem)
        try:
            from telepick.objectdb.segment import Box, template_from_selection
        except ImportError as error:
            raise InputError(f"Select needs the object library's segmentation ({error.name} is missing)") from error
        cloud = self.cloud
        box = None
        point = None
        if command.get("box") is not None:
            lower, upper = command["box"]
            box = Box.from_min_max(lower, upper)
        elif command.get("point") is not None:
            point = np.asarray(command["point"], dtype=float)
        else:
            raise InputError("click the object in the model, or drag a box around it")
        self._progress(f"Select: cutting {name} out of the model")
        template, _ = await asyncio.to_thread(
            template_from_selection,
            name,
            cloud.points,
            normals=cloud.normals,
            colours=cloud.colours,
            box=box,
            point=point,
            material=str(command.get("material", ""))[:64],
            colour=str(command.get("colour", ""))[:64],
            stamp_nanos=time.time_ns(),
            search_radius_m=self.settings.tasks.selection_radius_m,
        )
        self._progress(f"Select: storing {name} in the object library")
        stored = await self._first_reply(
            keys.objectdb_object(self.cell, name), ObjectTemplate, self.settings.tasks.objectdb_timeout_s, payload=template
        )
        if stored is None:
            raise InputError("the object library did not answer in time")
        self.templates.pop(name, None)
        self.say(
            f"Stored template {stored.name} ({len(stored.points)} points, version {stored.version}); "
            "press Initialization to find it in the cell."
        )

    async def _planner_request(self, label: str, selector: str, payload: Any, timeout_s: float) -> PlanProgress:
        problem = self._not_running("planner")
        if problem:
            raise InputError(problem)
        outcome = None
        self.planner_text = f"{label}: planning"
        async for reply in self.bus.query(selector, PlanProgress, payload=payload, timeout_s=timeout_s):
            text = " - ".join(part for part in (reply.step.replace("_", " "), reply.message) if part) or reply.state
            self.planner_text = f"{label}: {text}"
            self._progress(f"{label}: {text}")
            if reply.state in ("succeeded", "failed"):
                outcome = reply
        if outcome is None:
            self.planner_text = f"{label}: no answer"
            raise InputError("the planner did not finish in time")
        self.planner_text = f"{label}: {outcome.state}"
        if outcome.state != "succeeded":
            raise InputError(outcome.message or f"{label} failed")
        return outcome

    async def _pick(self, command: dict[str, Any]) -> None:
        instance = str(command.get("instance_id", ""))
        found = {d.instance_id for d in self.detections.detections} if self.detections else set()
        if instance not in found:
            raise InputError("choose a detected instance in the pick list first (Initialization finds them)")
        self._progress(f"Pick Up: asking the planner for {instance}")
        request = PickRequest(stamp_nanos=time.time_ns(), instance_id=instance)
        await self._planner_request("Pick Up", keys.planner_pick(self.cell), request, self.settings.tasks.pick_timeout_s)
        self.picked = instance
        self.broadcast(_json({"type": "picked", "id": instance}))
        self.say(f"Picked {instance}.")

    async def _place(self, command: dict[str, Any]) -> None:
        target = command.get("target") or self.place_target
        if target is None:
            raise InputError("click a surface in the model to choose where the object goes")
        self.set_target(target)
        self._progress("Place: asking the planner")
        request = PlaceRequest(stamp_nanos=time.time_ns(), target_in_world=np.asarray(target, dtype=np.float64))
        outcome = await self._planner_request("Place", keys.planner_place(self.cell), request, self.settings.tasks.place_timeout_s)
        if outcome.world_from_object is not None and self.picked is not None:
            self._moved(self.picked, np.asarray(outcome.world_from_object))
        self.say(f"Placed {self.picked or 'the object'} at ({', '.join(f'{v:.3f}' for v in target)}) m.")
        self.broadcast(_json({"type": "placed", "id": self.picked, "target": list(target)}))
        self.picked = None
