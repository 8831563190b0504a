"""The planner service: the operator's Pick Up and Place, executed through the robot.

| key | model | direction |
|---|---|---|
| ``planner/pick`` | PickRequest -> PlanProgress... | queryable: plan, then execute step by step |
| ``planner/place`` | PlaceRequest -> PlanProgress... | queryable |
| ``robot/state`` | JointState | in (the arm's configuration before planning) |
| ``sim/world`` | World | in, optional (the cell's static boxes; else the default cell) |
| ``detector/detections`` | Detections | queried: where the instance is |
| ``fusion/cloud`` | PointCloud | queried: the cell model the detections were made on |
| ``objectdb/objects/<name>`` | ObjectTemplate | queried: shape and grasps of the template |
| ``objectdb/change``, ``objectdb/list`` | ObjectChange, ObjectList | in / queried: grasps precomputed |
| ``objectdb/grasps/<name>`` | GraspsUpdate | queried: grasps computed here, stored with the template |
| ``robot/execute``, ``robot/gripper``, ``robot/stop`` | Trajectory, GripperCommand, StopCommand | out |

Each request is planned in full before the arm moves (in a worker thread, so the loop keeps
serving); steps then run one by one, each reported as it starts and ends. Any failure (no plan,
a refused or stopped trajectory, a grasp that closed on nothing) stops the arm (``robot/stop``)
and ends the request with ``failed`` and the reason. Grasps are computed once per template
version and stored with it in objectdb (a restarted planner reads them back), ahead of any
pick: for the whole library at start and for every template objectdb announces on
``objectdb/change`` (a pick of a template still being prepared waits for that computation
rather than starting another). The cell model is taken from fusion when the detections change; objects the
planner moved are tracked in it until then.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field

import numpy as np

from telepick import keys
from telepick.bus import Bus, Request
from telepick.errors import InputError, TelepickError
from telepick.messages import (
    Detections,
    GraspsUpdate,
    JointState,
    ObjectTemplate,
    PointCloud,
    Trajectory,
)
from telepick.messages.planner import PickRequest, PlaceRequest, PlanProgress
from telepick.messages.robot_sim import (
    ExecuteProgress,
    ExecuteState,
    GripperCommand,
    GripperState,
    StopCommand,
    World,
)
from telepick.robot.kinematics import JOINT_NAMES, RobotModel, ur5e_limits

from .collision import CellModel, StaticBox, default_boxes
from .config import PlannerSettings
from .grasps import Grasp, antipodal_grasps, grasps_from_message, grasps_to_message
from .sequence import HeldObject, SequenceError, Sequencer, SequenceSettings, Step, place_centre

__all__ = ["PlannerNode", "Settings", "run", "sequence_settings"]

Settings = PlannerSettings

log = logging.getLogger("telepick.planner")


class PlannerError(InputError):
    """A pick or place that cannot be done; the message says why."""


def sequence_settings(settings: PlannerSettings) -> SequenceSettings:
    """The sequencer's parameters from the service settings."""
    m = settings.motion
    return SequenceSettings(
        approach_distance_m=m.approach_distance_m, lift_distance_m=m.lift_distance_m, planner=m.planner,
        plan_time_s=m.plan_time_s, simplify_time_s=m.simplify_time_s, resolution_rad=m.resolution_rad,
        velocity_fraction=m.velocity_fraction, acceleration_rad_s2=m.acceleration_rad_s2,
        line_velocity_fraction=m.line_velocity_fraction, line_acceleration_rad_s2=m.line_acceleration_rad_s2,
        margin_m=m.margin_m, contact_margin_m=m.contact_margin_m, octree_resolution_m=settings.octree_resolution_m,
    )  # fmt: skip


def hull_vertices(vertices: np.ndarray) -> np.ndarray:
    """The vertices of the convex hull (what the collision model uses), fewer to hull again."""
    from scipy.spatial import ConvexHull

    vertices = np.asarray(vertices, dtype=float)
    try:
        return vertices[ConvexHull(vertices).vertices]
    except Exception:  # degenerate (flat) shapes: keep them as they are
        return vertices


def template_shape(template: ObjectTemplate) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface points, outward normals and hull vertices of a template (object frame)."""
    points = np.asarray(template.points, dtype=float)
    if template.normals is not None:
        normals = np.asarray(template.normals, dtype=float)
    else:
        normals = points - points.mean(axis=0)
    hull = np.asarray(template.mesh_vertices, dtype=float) if template.mesh_vertices is not None else points
    return points, normals, hull


@dataclass
class PlannerNode:
    """The service's state and its two handlers (testable on an InMemoryBus)."""

    settings: PlannerSettings
    bus: Bus
    model: RobotModel = field(default_factory=RobotModel)
    grasp_jobs: dict[tuple[str, int], asyncio.Future] = field(default_factory=dict)
    held: HeldObject | None = None
    sequencer: Sequencer | None = None
    model_stamp_nanos: int = -1
    moved: dict[str, np.ndarray] = field(default_factory=dict)  # instance -> where we put it
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)

    @property
    def cell_key(self) -> str:
        return self.settings.bus.cell

    # -- inputs from the bus -----------------------------------------------------------------
    async def _state(self) -> np.ndarray:
        sub = self.bus.subscribe(keys.robot_state(self.cell_key), JointState)
        try:
            state = await sub.next(timeout_s=self.settings.state_timeout_s)
        except TimeoutError as error:
            raise PlannerError(f"no robot state on {keys.robot_state(self.cell_key)}") from error
        finally:
            sub.close()
        names = list(state.joint_names)
        return np.asarray(state.positions_rad, dtype=float)[[names.index(n) for n in JOINT_NAMES]]

    async def _first(self, key: str, model: type, *, payload=None, timeout_s: float | None = None):  # noqa: ANN001, ANN202
        async for reply in self.bus.query(key, model, payload=payload, timeout_s=timeout_s or self.settings.query_timeout_s):
            return reply
        return None

    async def _cell(self) -> Sequencer:
        """The sequencer on the current cell model (rebuilt when the detections' model changes)."""
        detections = await self._detections()
        if self.sequencer is not None and detections.model_stamp_nanos == self.model_stamp_nanos:
            return self.sequencer
        cloud = await self._first(keys.fusion_cloud(self.cell_key), PointCloud)
        points = np.zeros((0, 3)) if cloud is None else np.asarray(cloud.points, dtype=float)
        world_from_base, boxes = await self._static_cell()
        cell = CellModel(world_from_base=world_from_base, boxes=boxes, cloud_points=points)
        self.sequencer = await asyncio.to_thread(
            Sequencer, self.model, cell, ur5e_limits(), sequence_settings(self.settings)
        )
        self.model_stamp_nanos = detections.model_stamp_nanos
        self.moved.clear()
        log.info("cell model: %d cloud points (%d obstacles above the table)", len(points), len(cell.obstacle_points()))
        return self.sequencer

    async def _static_cell(self) -> tuple[np.ndarray, list[StaticBox]]:
        sub = self.bus.subscribe(keys.sim_world(self.cell_key), World)
        try:
            world = await sub.next(timeout_s=1.5)
        except TimeoutError:
            # A real cell: the default twin layout stands in for the measured one.
            boxes = default_boxes()
            world_from_base = np.diag([1.0, -1.0, -1.0, 1.0])
            world_from_base[2, 3] = 1.2
            return world_from_base, boxes
        finally:
            sub.close()
        boxes = [
            StaticBox(b.name, np.asarray(b.box_size_m, dtype=float), np.asarray(b.world_from_body, dtype=float))
            for b in world.bodies
            if b.static and b.box_size_m is not None
        ]
        return np.asarray(world.world_from_base, dtype=float), boxes

    async def _detections(self) -> Detections:
        detections = await self._first(keys.detector_detections(self.cell_key), Detections)
        if detections is None:
            raise PlannerError("no detections yet: scan and initialise first")
        return detections

    async def _template_grasps(self, name: str) -> tuple[list[Grasp], np.ndarray, np.ndarray]:
        """The template's grasps, hull and the centre a place sets on its target (from the cache,
        a computation under way, or now)."""
        template = await self._first(keys.objectdb_object(self.cell_key, name), ObjectTemplate)
        if template is None:
            raise PlannerError(f"the object library has no template {name!r}")
        return await self.prepare(template)

    async def prepare(self, template: ObjectTemplate) -> tuple[list[Grasp], np.ndarray, np.ndarray]:
        """Compute (once per name and version) a template's grasps, hull and place centre, in a
        worker thread.

        Called when objectdb announces a put, for every template at start, and at pick time;
        a computation already under way is awaited, not repeated.
        """
        key = (template.name, template.version)
        job = self.grasp_jobs.get(key)
        if job is None:
            job = self.grasp_jobs[key] = asyncio.ensure_future(self._compute_grasps(template))
            job.add_done_callback(lambda done: done.cancelled() or done.exception())  # never "unretrieved"
        try:
            return await asyncio.shield(job)
        except Exception:
            self.grasp_jobs.pop(key, None)  # a failed computation may be tried again
            raise

    async def _compute_grasps(self, template: ObjectTemplate) -> tuple[list[Grasp], np.ndarray, np.ndarray]:
        """The grasps stored with the template, else computed now and stored with it; its hull
        and the centre a place sets on its target (:func:`~.sequence.place_centre`)."""
        started = time.perf_counter()
        points, normals, hull = template_shape(template)
        if template.grasps is not None:
            grasps, hull = grasps_from_message(template.grasps), await asyncio.to_thread(hull_vertices, hull)
            source = "stored with the template"
        else:
            grasps, hull = await asyncio.to_thread(lambda: (antipodal_grasps(points, normals), hull_vertices(hull)))
            await self._store_grasps(template, grasps)
            source = "computed"
        centre = await asyncio.to_thread(place_centre, template.points, template.mesh_vertices)
        log.info(
            "%d grasps for %s v%d (%s) in %.2f s",
            len(grasps), template.name, template.version, source, time.perf_counter() - started,
        )  # fmt: skip
        return grasps, hull, centre

    async def _store_grasps(self, template: ObjectTemplate, grasps: list[Grasp]) -> None:
        """Put the grasps into objectdb with the template (a failure only costs a recomputation later)."""
        update = GraspsUpdate(
            stamp_nanos=time.time_ns(), name=template.name, version=template.version, grasps=grasps_to_message(grasps)
        )
        try:
            await self._first(keys.objectdb_grasps(self.cell_key, template.name), ObjectTemplate, payload=update)
        except TelepickError as error:
            log.warning("could not store the grasps of %s v%d: %s", template.name, template.version, error)

    async def prepare_by_name(self, name: str, version: int | None = None) -> None:
        """Fetch a template from objectdb and prepare it (background: failures are logged only)."""
        if version is not None and (name, version) in self.grasp_jobs:
            return
        try:
            template = await self._first(keys.objectdb_object(self.cell_key, name), ObjectTemplate)
            if template is not None:
                await self.prepare(template)
        except Exception as error:  # a background warm-up: the pick computes what is missing
            log.warning("could not prepare the grasps of %s: %s", name, error)

    async def watch_library(self) -> None:
        """Prepare every template in the library, then each one objectdb stores from now on."""
        from telepick.messages.objectdb import ObjectChange, ObjectList

        cell = self.cell_key
        changes = self.bus.subscribe(keys.objectdb_change(cell), ObjectChange)
        background: set[asyncio.Task] = set()

        def spawn(name: str, version: int | None) -> None:
            task = asyncio.create_task(self.prepare_by_name(name, version))
            background.add(task)
            task.add_done_callback(background.discard)

        try:
            try:
                listing = await self._first(keys.objectdb_list(cell), ObjectList, timeout_s=5.0)
            except Exception as error:  # objectdb not up yet: its change events will come
                log.info("object library not listed at start (%s)", error)
                listing = None
            for info in listing.objects if listing is not None else []:
                spawn(info.name, info.version)
            while True:
                change = await changes.next()
                if change.change == "put":
                    spawn(change.name, change.version)
                else:
                    for key in [k for k in self.grasp_jobs if k[0] == change.name]:
                        self.grasp_jobs.pop(key, None)
        finally:
            changes.close()
            for task in background:
                task.cancel()

    # -- execution -------------------------------------------------------------------------
    async def _execute(self, step: Step) -> tuple[float, str]:
        """Run one step on the robot; (robot seconds, message). PlannerError if it failed."""
        cell = self.cell_key
        if step.path is not None:
            path = step.path
            trajectory = Trajectory(
                stamp_nanos=time.time_ns(), joint_names=JOINT_NAMES, positions_rad=path.positions_rad,
                times_from_start_s=path.times_s, velocities_rad_s=path.velocities_rad_s,
            )  # fmt: skip
            last: ExecuteProgress | None = None
            async for reply in self.bus.query(keys.robot_execute(cell), ExecuteProgress, payload=trajectory, timeout_s=path.duration_s + 15.0):
                last = reply
            if last is None or last.state is not ExecuteState.SUCCEEDED:
                why = "no reply" if last is None else f"{last.state.value}: {last.message}"
                raise PlannerError(f"the robot did not complete {step.name} ({why})")
            return path.duration_s, last.message
        command = GripperCommand(
            stamp_nanos=time.time_ns(), width_m=float(step.gripper_width_m or 0.0),
            speed_m_s=self.settings.gripper_speed_m_s, force_n=self.settings.gripper_force_n,
        )  # fmt: skip
        started = time.perf_counter()
        state = await self._first(keys.robot_gripper(cell), GripperState, payload=command, timeout_s=10.0)
        if state is None:
            raise PlannerError(f"the gripper did not answer ({step.name})")
        if step.name == "close" and state.holding is None:
            raise PlannerError("the gripper closed on nothing: the object is not where the model has it")
        return time.perf_counter() - started, state.message

    def _dump(self, action: str, instance: str, sequencer: Sequencer, **inputs: object) -> None:
        """Save a failed plan's inputs (cell model included) for offline replay, if asked to."""
        folder = self.settings.dump_dir
        if folder is None:
            return
        import pickle

        try:
            folder.mkdir(parents=True, exist_ok=True)
            path = folder / f"{action}-{instance.replace('#', '_')}-{time.time_ns()}.pickle"
            path.write_bytes(pickle.dumps({"action": action, "instance": instance, "cell": sequencer.cell, **inputs}))
            log.info("inputs of the failed %s saved to %s", action, path)
        except Exception as error:  # diagnostics must not fail the request twice
            log.warning("could not save the failed %s's inputs: %s", action, error)

    def _stop(self, reason: str) -> None:
        try:
            self.bus.publish(keys.robot_stop(self.cell_key), StopCommand(stamp_nanos=time.time_ns(), reason=reason))
        except Exception:  # stopping must never raise on top of the failure
            log.exception("could not publish robot/stop")

    async def _run_steps(self, action: str, instance: str, steps: list[Step], compute_s: float) -> AsyncIterator[PlanProgress]:
        robot_s = 0.0
        for step in steps:
            yield PlanProgress(stamp_nanos=time.time_ns(), action=action, instance_id=instance, step=step.name,  # type: ignore[arg-type]
                               state="running", robot_time_s=robot_s, compute_time_s=compute_s)  # fmt: skip
            seconds, message = await self._execute(step)
            robot_s += seconds
            yield PlanProgress(stamp_nanos=time.time_ns(), action=action, instance_id=instance, step=step.name,  # type: ignore[arg-type]
                               state="step_done", message=message, robot_time_s=robot_s, compute_time_s=compute_s)  # fmt: skip

    # -- handlers --------------------------------------------------------------------------
    async def on_pick(self, request: Request) -> AsyncIterator[PlanProgress]:
        wanted = request.decode(PickRequest)
        instance = wanted.instance_id
        if self.lock.locked():
            raise PlannerError("the planner is busy with another request")
        async with self.lock:
            started = time.perf_counter()
            robot_s = 0.0
            yield PlanProgress(stamp_nanos=time.time_ns(), action="pick", instance_id=instance, state="planning")
            try:
                if self.held is not None:
                    raise PlannerError(f"already holding {self.held.instance_id}: place it first")
                sequencer = await self._cell()
                detections = await self._detections()
                found = [d for d in detections.detections if d.instance_id == instance]
                if not found:
                    known = ", ".join(d.instance_id for d in detections.detections) or "none"
                    raise PlannerError(f"no detected instance {instance!r} (detected: {known})")
                detection = found[0]
                grasps, hull, centre = await self._template_grasps(detection.name)
                pose = self.moved.get(instance, np.asarray(detection.world_from_object, dtype=float))
                q_now = await self._state()
                try:
                    plan = await asyncio.to_thread(
                        lambda: sequencer.plan_pick(
                            q_now, instance_id=instance, world_from_object=pose, grasps=grasps,
                            vertices_in_object=hull, centre_in_object=centre,
                        )
                    )
                except SequenceError:
                    self._dump("pick", instance, sequencer, q_now=q_now, world_from_object=pose, grasps=grasps, hull=hull)
                    raise
                compute_s = time.perf_counter() - started
                log.info("pick %s planned in %.2f s (%d steps)", instance, compute_s, len(plan.steps))
                async for progress in self._run_steps("pick", instance, plan.steps, compute_s):
                    robot_s = progress.robot_time_s
                    yield progress
                self.held = plan.held
            except (SequenceError, TelepickError) as error:
                yield self._failed("pick", instance, error, started=started, robot_s=robot_s)
                return
            yield PlanProgress(stamp_nanos=time.time_ns(), action="pick", instance_id=instance, state="succeeded",
                               message=f"holding {instance}", robot_time_s=robot_s, compute_time_s=compute_s)  # fmt: skip

    def _failed(self, action: str, instance: str, error: Exception, *, started: float, robot_s: float) -> PlanProgress:
        """Stop the arm and say why the request failed (the final reply)."""
        reason = getattr(error, "reason", None) or str(error)
        self._stop(f"{action} {instance} failed")
        log.warning("%s %s failed: %s", action, instance, reason)
        return PlanProgress(
            stamp_nanos=time.time_ns(), action=action, instance_id=instance, state="failed", message=reason,
            robot_time_s=robot_s, compute_time_s=time.perf_counter() - started - robot_s,
        )  # fmt: skip

    async def on_place(self, request: Request) -> AsyncIterator[PlanProgress]:
        wanted = request.decode(PlaceRequest)
        target = np.asarray(wanted.target_in_world, dtype=float)
        if self.lock.locked():
            raise PlannerError("the planner is busy with another request")
        async with self.lock:
            started = time.perf_counter()
            held = self.held
            instance = "" if held is None else held.instance_id
            robot_s = 0.0
            yield PlanProgress(stamp_nanos=time.time_ns(), action="place", instance_id=instance, state="planning")
            try:
                if held is None or self.sequencer is None:
                    raise PlannerError("holding nothing: pick an object first")
                sequencer = self.sequencer
                q_now = await self._state()
                try:
                    plan = await asyncio.to_thread(sequencer.plan_place, q_now, held, target)
                except SequenceError:
                    self._dump("place", instance, sequencer, q_now=q_now, held=held, target=target)
                    raise
                compute_s = time.perf_counter() - started
                log.info("place %s planned in %.2f s", instance, compute_s)
                async for progress in self._run_steps("place", instance, plan.steps, compute_s):
                    robot_s = progress.robot_time_s
                    if progress.step == "open" and progress.state == "step_done":
                        self.held = None
                        resting = plan.world_from_object.copy()
                        resting[2, 3] -= sequencer.settings.place_drop_m
                        self.moved[instance] = resting
                        await asyncio.to_thread(sequencer.object_placed, held, resting)
                        progress = progress.model_copy(update={"world_from_object": resting})
                    yield progress
            except (SequenceError, TelepickError) as error:
                yield self._failed("place", instance, error, started=started, robot_s=robot_s)
                return
            yield PlanProgress(stamp_nanos=time.time_ns(), action="place", instance_id=instance, state="succeeded",
                               message=f"placed {instance}", robot_time_s=robot_s, compute_time_s=compute_s,
                               world_from_object=self.moved.get(instance))  # fmt: skip


async def run(settings: Settings, bus: Bus) -> None:
    """Serve pick and place until cancelled."""
    node = PlannerNode(settings, bus)
    cell = settings.bus.cell
    tokens = [bus.serve(keys.planner_pick(cell), node.on_pick), bus.serve(keys.planner_place(cell), node.on_place)]
    log.info("planner up: %s, octree %.0f mm", settings.motion.planner, settings.octree_resolution_m * 1000)
    try:
        await node.watch_library()  # runs until cancelled
        await asyncio.Event().wait()
    finally:
        for token in tokens:
            token.undeclare()
