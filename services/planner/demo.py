"""``telepick demo``: the operator's whole workflow on the twin, headless, scored on its ground truth.

By default every service but the planner runs in a process of its own, as ``telepick up`` runs
them: a Zenoh router in this process on a free loopback port, and ``python -m telepick.cli run
<service> --connect <endpoint>`` children (robot with the ``sim`` driver and the seed's cell,
objectdb on a temporary library, fusion, the detector, and capture during the scan), each
configured by its ``TELEPICK_<SERVICE>_*`` variables. The planner and this orchestration run
here on a :class:`~telepick.bus.ZenohBus`. Separate processes keep the robot's 500 Hz control
loop clear of the GIL while fusion, the detector and the planner compute. Children are stopped
whatever happens (``finally``, ``atexit``, and they die with this process); one that exits on
its own ends the demo with its exit code and the last lines of its log.

``--in-process`` runs every service in this process on one :class:`~telepick.bus.InMemoryBus`
instead (no router, no ports: for tests; the robot's control loop then shares the GIL).

1. the templates of the twin's objects go into objectdb (the planner computes their grasps as
   objectdb announces them, before the clock starts);
2. **scan**: the robot drives the default scan path while capture renders and fusion fuses;
3. **mesh**: fusion's Screened Poisson of the model; **detect**: ``detector/initialize``
   (``--detections truth``: the twin's true poses instead, which scores the planner alone);
4. for every object: **pick** it by its detected instance, **place** it at a free target on the
   table (chosen on the cell model), and check in ``sim/world`` where it really lies.

The report (``--report``): per object ``name``, ``detect_error_mm``/``deg`` (detected vs true
pose; null when not detected), ``picked``, ``placed_error_mm`` (how far its centre lies from the
target point, across the table), ``robot_time_s``, ``compute_time_s``, ``handling_time_s`` (pick request to the
object released at its target), plus totals.
"""

from __future__ import annotations

import asyncio
import atexit
import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from telepick import keys
from telepick.bus import Bus, InMemoryBus
from telepick.messages import Detections, ObjectTemplate, PointCloud
from telepick.messages.detector import DetectRequest
from telepick.messages.planner import PickRequest, PlaceRequest, PlanProgress
from telepick.messages.robot_sim import World
from telepick.runtime import TWIN_ENV, twin_env
from telepick.transforms import rotation_angle_deg
from telepick.up import stop_processes

__all__ = ["DemoError", "choose_target", "pose_errors", "run_demo"]

log = logging.getLogger("telepick.demo")

STOP_GRACE_S = 8.0
START_TIMEOUT_S = 90.0  # a child imports open3d and friends on a busy machine



def _twin_settings(name: str, model: type[Any], **overrides: Any) -> Any:
    """A service's settings as ``telepick up`` gives them on the twin (TWIN_ENV under the environment)."""
    saved = dict(os.environ)
    os.environ.update(twin_env(name, saved))
    try:
        return model(**overrides)
    finally:
        os.environ.clear()
        os.environ.update(saved)


class DemoError(Exception):
    """The demo cannot go on (a service died or never came up); the message says which and why."""


def pose_errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Translation (mm) and rotation (deg) between two poses."""
    translation = float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3]) * 1000)
    return translation, rotation_angle_deg(estimate[:3, :3].T @ truth[:3, :3])


PLACE_TARGETS = 3  # targets tried for one part before the demo gives up on placing it


def choose_target(
    occupied_xy: np.ndarray,
    *,
    radius_m: float,
    avoid_xy: list[np.ndarray],
    rng: np.random.Generator,
    table_half_m: tuple[float, float] = (0.6, 0.4),
    reach_m: float = 0.40,
    min_reach_m: float = 0.16,
    clearance_m: float = 0.03,
) -> np.ndarray | None:
    """A free place on the table: no cell-model point within the object's radius + clearance,
    between ``min_reach_m`` and ``reach_m`` from the arm's base axis (the hanging UR5e cannot
    point its tool down within its shoulder offset, d4 = 0.133 m, of that axis)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(occupied_xy) if len(occupied_xy) else None
    candidates = rng.uniform([-reach_m, -reach_m], [reach_m, reach_m], (400, 2))
    distance = np.linalg.norm(candidates, axis=1)
    candidates = candidates[(distance <= reach_m) & (distance >= min_reach_m)]
    margin = radius_m + 0.06
    inside = (np.abs(candidates[:, 0]) <= table_half_m[0] - margin) & (np.abs(candidates[:, 1]) <= table_half_m[1] - margin)
    for xy in candidates[inside]:
        if tree is not None and tree.query_ball_point(xy, radius_m + clearance_m):
            continue
        if any(np.linalg.norm(xy - other) < 0.1 for other in avoid_xy):
            continue
        return xy
    return None


async def _first(bus: Bus, key: str, model: type, **kwargs: Any) -> Any:
    async for reply in bus.query(key, model, **kwargs):
        return reply
    return None


async def _request(bus: Bus, key: str, payload: Any, timeout_s: float, say: Callable[[str], None]) -> PlanProgress | None:
    last = None
    async for progress in bus.query(key, PlanProgress, payload=payload, timeout_s=timeout_s):
        last = progress
        if progress.state == "step_done":
            say(f"    {progress.action} {progress.step}: done ({progress.robot_time_s:.1f} s robot)")
        elif progress.state == "failed":
            say(f"    {progress.action} failed: {progress.message}")
    return last


def _match(detections: Detections, name: str, truth: np.ndarray, used: set[str]) -> Any:
    """The unused detection of template ``name`` nearest the true pose."""
    best, best_distance = None, np.inf
    for detection in detections.detections:
        if detection.name != name or detection.instance_id in used:
            continue
        distance = float(np.linalg.norm(np.asarray(detection.world_from_object)[:3, 3] - truth[:3, 3]))
        if distance < best_distance and distance < 0.08:
            best, best_distance = detection, distance
    return best


def _truth_detections(bodies: list, stamp_nanos: int) -> Detections:
    """The twin's true poses as Detections (``--detections truth``: the planner scored alone)."""
    from telepick.messages import Detection
    from telepick.robot.assets import asset_path, read_mesh

    items = []
    for body in bodies:
        name = body.mesh.rsplit("/", 1)[-1].removesuffix(".ply")
        vertices, _ = read_mesh(asset_path(body.mesh))
        items.append(Detection(
            instance_id=f"{name}#{len([i for i in items if i.name == name]) + 1}", name=name,
            world_from_object=np.asarray(body.world_from_body, dtype=float), score=1.0, fitness=1.0, rmse_m=0.0,
            bbox_min_m=vertices.min(axis=0), bbox_max_m=vertices.max(axis=0),
        ))  # fmt: skip
    return Detections(stamp_nanos=stamp_nanos, model_stamp_nanos=stamp_nanos, detections=items)


class _Services:
    """Where the services run: started, the capture switched on for the scan, all stopped."""

    async def start(self) -> Bus:
        raise NotImplementedError

    async def start_capture(self) -> None:
        raise NotImplementedError

    async def stop_capture(self) -> None:
        raise NotImplementedError

    async def stop(self) -> None:
        raise NotImplementedError


@dataclass
class _InProcess(_Services):
    """Every service a task on one InMemoryBus (``--in-process``)."""

    seed: int
    objects: int
    workdir: Path
    truth: bool
    bus: InMemoryBus = field(default_factory=InMemoryBus)
    tasks: dict[str, asyncio.Task] = field(default_factory=dict)

    def _start(self, name: str, coro: Awaitable[None]) -> None:
        self.tasks[name] = asyncio.create_task(coro, name=name)  # type: ignore[arg-type]

    async def start(self) -> Bus:
        from telepick.detector import service as detector_service
        from telepick.detector.config import DetectorSettings
        from telepick.fusion import service as fusion_service
        from telepick.fusion.config import FusionSettings
        from telepick.objectdb import service as objectdb_service
        from telepick.objectdb.config import ObjectDbSettings
        from telepick.robot import service as robot_service
        from telepick.robot.config import RobotSettings

        from . import service as planner_service
        from .config import PlannerSettings

        robot = RobotSettings()
        world = robot.sim.world.model_copy(update={"seed": self.seed, "object_count": self.objects})
        robot = robot.model_copy(update={"sim": robot.sim.model_copy(update={"world": world})})
        self._start("robot", robot_service.run(robot, self.bus))
        self._start("objectdb", objectdb_service.run(ObjectDbSettings(database_path=self.workdir / "objects.sqlite"), self.bus))
        self._start("fusion", fusion_service.run(_twin_settings("fusion", FusionSettings), self.bus))
        if not self.truth:
            settings = _twin_settings("detector", DetectorSettings, detect_on_new_model=False)
            self._start("detector", detector_service.run(settings, self.bus))
        self._start("planner", planner_service.run(PlannerSettings(), self.bus))
        await asyncio.sleep(0)
        return self.bus

    async def start_capture(self) -> None:
        from telepick.capture import service as capture_service
        from telepick.capture.config import CaptureSettings

        self._start("capture", capture_service.run(CaptureSettings(), self.bus))

    async def stop_capture(self) -> None:
        task = self.tasks.pop("capture", None)
        if task is not None:
            task.cancel()
            with contextlib.suppress(BaseException):
                await task

    async def stop(self) -> None:
        for task in self.tasks.values():
            task.cancel()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(asyncio.gather(*self.tasks.values(), return_exceptions=True), 10.0)


def free_endpoint() -> str:
    """A loopback TCP endpoint nobody listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{probe.getsockname()[1]}"


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Linux: the child gets SIGTERM when the demo process dies, however it dies."""
    if _PRCTL is not None:
        _PRCTL(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _load_prctl() -> Any:
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        return ctypes.CDLL("libc.so.6", use_errno=True).prctl
    except OSError:
        return None


_PRCTL = _load_prctl()


@dataclass
class _Child:
    name: str
    env: dict[str, str]
    log_path: Path
    process: subprocess.Popen[bytes] | None = None
    stopping: bool = False

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return "(no log)"
        return "\n".join(text[-lines:])


@dataclass
class _Processes(_Services):
    """A router here and each service a child process (the default)."""

    seed: int
    objects: int
    workdir: Path
    truth: bool
    say: Callable[[str], None]
    endpoint: str = field(default_factory=free_endpoint)
    children: dict[str, _Child] = field(default_factory=dict)
    router: Any = None
    bus: Any = None
    planner: asyncio.Task | None = None
    died: _Child | None = None

    def _env(self, name: str) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith(("TELEPICK_TLS_", "ZENOH_CONFIG"))}
        env["TELEPICK_CONNECT"] = self.endpoint
        env["PYTHONUNBUFFERED"] = "1"
        extra = {
            "robot": {"TELEPICK_ROBOT_DRIVER": "sim", "TELEPICK_ROBOT_SIM__WORLD__SEED": str(self.seed),
                      "TELEPICK_ROBOT_SIM__WORLD__OBJECT_COUNT": str(self.objects)},
            "objectdb": {"TELEPICK_OBJECTDB_DATABASE_PATH": str(self.workdir / "objects.sqlite")},
            "fusion": TWIN_ENV["fusion"],
            "detector": {"TELEPICK_DETECTOR_DETECT_ON_NEW_MODEL": "false", **TWIN_ENV["detector"]},
            "capture": {"TELEPICK_CAPTURE_SOURCE": "sim"},
        }  # fmt: skip
        env.update(extra.get(name, {}))
        return env

    def _spawn(self, name: str) -> _Child:
        child = _Child(name, self._env(name), self.workdir / f"{name}.log")
        command = [sys.executable, "-m", "telepick.cli", "run", name, "--connect", self.endpoint]
        with open(child.log_path, "ab") as out:
            child.process = subprocess.Popen(
                command, env=child.env, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                preexec_fn=_die_with_parent if _PRCTL is not None else None,  # noqa: PLW1509
            )  # fmt: skip
        self.children[name] = child
        _LIVE.add(self)
        log.info("started %s (pid %d), log %s", name, child.process.pid, child.log_path)
        return child

    def check(self) -> None:
        """DemoError if a child exited that was not asked to."""
        for child in self.children.values():
            if child.process is not None and not child.stopping and child.process.poll() is not None:
                self.died = child
                raise DemoError(
                    f"the {child.name} service exited with code {child.process.returncode}; "
                    f"the last lines of its log:\n{child.tail()}"
                )

    async def _wait_alive(self, names: list[str]) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        wanted = {keys.health(self.bus.cell, n) for n in names}
        while True:
            self.check()
            alive = set(await self.bus.alive(keys.health(self.bus.cell, "*"), timeout_s=1.0))
            if wanted <= alive:
                return
            if time.monotonic() > deadline:
                missing = ", ".join(sorted(k.rsplit("/", 1)[-1] for k in wanted - alive))
                raise DemoError(f"not up within {START_TIMEOUT_S:.0f} s: {missing}")
            await asyncio.sleep(0.3)

    async def start(self) -> Bus:
        from telepick.bus import ZenohBus
        from telepick.config import BusSettings
        from telepick.router import open_router

        from . import service as planner_service
        from .config import PlannerSettings

        self.router = open_router([self.endpoint])
        self.say(f"router on {self.endpoint}; services in processes of their own (logs in {self.workdir})")
        names = ["robot", "objectdb", "fusion"] + ([] if self.truth else ["detector"])
        for name in names:
            self._spawn(name)
        self.bus = ZenohBus.open(BusSettings(connect=[self.endpoint], tls=None))
        self.planner = asyncio.create_task(planner_service.run(PlannerSettings(), self.bus), name="planner")
        started = time.perf_counter()
        await self._wait_alive(names)
        self.say(f"services up in {time.perf_counter() - started:.1f} s: {', '.join(names)} (+ planner here)")
        return self.bus

    async def start_capture(self) -> None:
        self._spawn("capture")
        await self._wait_alive(["capture"])

    async def stop_capture(self) -> None:
        child = self.children.get("capture")
        if child is not None:
            await asyncio.to_thread(_stop_children, [child])

    async def stop(self) -> None:
        if self.planner is not None:
            self.planner.cancel()
            with contextlib.suppress(BaseException):
                await asyncio.wait_for(self.planner, 5.0)
        self.close()

    def warnings(self, limit: int = 20) -> dict[str, list[str]]:
        """Each child's WARNING and ERROR log lines (the last ``limit``), e.g. a late control loop."""
        out: dict[str, list[str]] = {}
        for name, child in self.children.items():
            try:
                lines = child.log_path.read_text(errors="replace").splitlines()
            except OSError:
                continue
            found = [line for line in lines if " WARNING " in line or " ERROR " in line]
            if found:
                out[name] = found[-limit:]
        return out

    def count(self, name: str, text: str) -> int:
        """Lines of a child's log that contain ``text``."""
        child = self.children.get(name)
        try:
            return 0 if child is None else sum(text in line for line in child.log_path.read_text(errors="replace").splitlines())
        except OSError:
            return 0

    def close(self) -> None:
        """Stop every child, close the bus and the router (idempotent, also run at exit)."""
        _stop_children(list(self.children.values()))
        if self.bus is not None:
            with contextlib.suppress(Exception):
                self.bus.close_now()
            self.bus = None
        if self.router is not None:
            with contextlib.suppress(Exception):
                self.router.close()
            self.router = None
        _LIVE.discard(self)

    def __hash__(self) -> int:
        return id(self)


_LIVE: set[_Processes] = set()


def _stop_children(children: list[_Child]) -> None:
    """SIGTERM, a grace period, then SIGKILL."""
    for child in children:
        child.stopping = True
    stop_processes([(c.name, c.process) for c in children if c.process is not None], STOP_GRACE_S)


def _terminate(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


@atexit.register
def _stop_all_at_exit() -> None:
    for services in list(_LIVE):
        services.close()


async def _watch(services: _Services, main: asyncio.Task) -> None:
    """Cancel ``main`` as soon as a child process dies (its reason is raised by the caller)."""
    if not isinstance(services, _Processes):
        return
    while not main.done():
        try:
            services.check()
        except DemoError:
            main.cancel()
            return
        await asyncio.sleep(0.5)


async def _demo(
    seed: int, objects: int, say: Callable[[str], None], workdir: Path, truth: bool = False, in_process: bool = False
) -> dict:
    services: _Services = (
        _InProcess(seed, objects, workdir, truth) if in_process else _Processes(seed, objects, workdir, truth, say)
    )
    try:
        bus = await services.start()
        main = asyncio.create_task(_workflow(bus, services, seed, say, truth))
        watcher = asyncio.create_task(_watch(services, main))
        try:
            report = await main
            await services.stop()
            if isinstance(services, _Processes):
                report["service_warnings"] = services.warnings()
                behind = services.count("robot", "control loop fell")
                report["robot_loop_fell_behind"] = behind
                say(f"robot control loop (own process): fell behind {behind} times")
            return report
        except BaseException as error:
            if isinstance(services, _Processes):
                if services.died is None:
                    with contextlib.suppress(DemoError):
                        services.check()  # a failure that a dying child caused says so
                child = services.died
                if child is not None:
                    raise DemoError(
                        f"the {child.name} service exited with code {child.process.returncode if child.process else '?'}; "
                        f"the last lines of its log:\n{child.tail()}"
                    ) from (None if isinstance(error, asyncio.CancelledError) else error)
            raise
        finally:
            watcher.cancel()
    finally:
        await services.stop()


async def _workflow(bus: Bus, services: _Services, seed: int, say: Callable[[str], None], truth: bool) -> dict:
    from telepick.objectdb.files import template_from_file
    from telepick.robot.assets import asset_path, read_mesh
    from telepick.robot.cli import run_scan

    report: dict[str, Any] = {"seed": seed, "detections": "truth" if truth else "detector", "objects": []}
    world = await bus.subscribe(keys.sim_world(bus.cell), World).next(timeout_s=20.0)
    bodies = [b for b in world.bodies if not b.static]
    names = sorted({b.mesh.rsplit("/", 1)[-1].removesuffix(".ply") for b in bodies})
    say(f"twin: seed {seed}, {len(bodies)} objects ({', '.join(b.name for b in bodies)})")
    for name in names:
        template = template_from_file(name, asset_path(f"objects/{name}.ply"), stamp_nanos=time.time_ns())
        await _first(bus, keys.objectdb_object(bus.cell, name), ObjectTemplate, payload=template, timeout_s=20.0)
    say(f"objectdb: {len(names)} templates stored")
    # Scan: the camera streams while the robot drives the scan path.
    started = time.perf_counter()
    await services.start_capture()
    await run_scan(bus, speed=0.25, timeout_s=20.0)
    await services.stop_capture()
    await asyncio.sleep(0.5)
    cloud = await _first(bus, keys.fusion_cloud(bus.cell), PointCloud, timeout_s=60.0)
    say(f"scan + fusion: {len(cloud.points)} points in {time.perf_counter() - started:.1f} s")
    report["scan_s"] = round(time.perf_counter() - started, 2)
    started = time.perf_counter()
    try:
        from telepick.messages import Mesh

        mesh = await _first(bus, keys.fusion_mesh(bus.cell), Mesh, timeout_s=120.0)
        say(f"mesh: {len(mesh.triangles)} triangles in {time.perf_counter() - started:.1f} s")
    except Exception as error:  # the mesh is for the operator; the pick does not need it
        say(f"mesh failed: {error}")
    started = time.perf_counter()
    if truth:
        detections = _truth_detections(bodies, time.time_ns())

        async def latest(request: Any) -> Detections:
            return detections

        bus.serve(keys.detector_detections(bus.cell), latest)
    else:
        detections = await _first(
            bus, keys.detector_initialize(bus.cell), Detections, payload=DetectRequest(stamp_nanos=time.time_ns()), timeout_s=600.0
        )
    report["detect_s"] = round(time.perf_counter() - started, 2)
    say(f"detect: {len(detections.detections)} instances in {report['detect_s']:.1f} s")
    occupied = np.asarray(cloud.points, dtype=float)
    occupied = occupied[occupied[:, 2] > 0.41][:, :2]
    rng = np.random.default_rng(seed)
    used: set[str] = set()
    placed_xy: list[np.ndarray] = []
    for body in bodies:
        truth = np.asarray(body.world_from_body, dtype=float)
        name = body.mesh.rsplit("/", 1)[-1].removesuffix(".ply")
        entry: dict[str, Any] = {"name": body.name, "detect_error_mm": None, "detect_error_deg": None, "picked": False,
                                 "placed_error_mm": None, "robot_time_s": 0.0, "compute_time_s": 0.0, "handling_time_s": None}  # fmt: skip
        report["objects"].append(entry)
        detection = _match(detections, name, truth, used)
        if detection is None:
            entry["error"] = "not detected"
            say(f"{body.name}: not detected")
            continue
        used.add(detection.instance_id)
        mm, deg = pose_errors(np.asarray(detection.world_from_object), truth)
        entry["detect_error_mm"], entry["detect_error_deg"] = round(mm, 2), round(deg, 2)
        say(f"{body.name}: detected as {detection.instance_id} ({mm:.1f} mm, {deg:.1f} deg off)")
        handling_start = time.perf_counter()
        pick = await _request(bus, keys.planner_pick(bus.cell), PickRequest(stamp_nanos=time.time_ns(), instance_id=detection.instance_id), 120.0, say)
        if pick is None or pick.state != "succeeded":
            entry["error"] = "pick: " + (pick.message if pick else "no reply")
            continue
        entry["picked"] = True
        # A free target, away from the object's old place and from earlier targets.
        extent = np.asarray(detection.bbox_max_m) - np.asarray(detection.bbox_min_m)
        radius = float(np.linalg.norm(extent[:2]) / 2)
        own = np.linalg.norm(occupied - truth[:2, 3], axis=1) > radius + 0.02
        # A refused place (as an operator would) gets another target; the part stays held.
        tried: list[np.ndarray] = []
        place = None
        place_compute_s = 0.0
        for _ in range(PLACE_TARGETS):
            xy = choose_target(occupied[own], radius_m=radius, avoid_xy=[truth[:2, 3], *placed_xy, *tried], rng=rng)
            if xy is None:
                break
            tried.append(xy)
            target = np.array([xy[0], xy[1], 0.40])
            place = await _request(bus, keys.planner_place(bus.cell), PlaceRequest(stamp_nanos=time.time_ns(), target_in_world=target), 120.0, say)
            place_compute_s += place.compute_time_s if place else 0.0
            if place is None or place.state == "succeeded" or place.robot_time_s > 0:
                break  # placed, or failed while moving: not a refusal to try elsewhere
        entry["robot_time_s"] = round(pick.robot_time_s + (place.robot_time_s if place else 0.0), 2)
        entry["compute_time_s"] = round(pick.compute_time_s + place_compute_s, 2)
        if not tried:
            entry["error"] = "no free target on the table"
            continue
        if place is None or place.state != "succeeded":
            entry["error"] = "place: " + (place.message if place else "no reply")
            continue
        placed_xy.append(xy)
        entry["handling_time_s"] = round(time.perf_counter() - handling_start, 2)
        await asyncio.sleep(0.3)
        now = await bus.subscribe(keys.sim_world(bus.cell), World).next(timeout_s=5.0)
        lying = next(b for b in now.bodies if b.name == body.name)
        # Where the object's centre (of its bounding box: the shipped meshes' origin) lies on the
        # table vs the target point.
        vertices, _ = read_mesh(asset_path(body.mesh))
        centre = np.append((vertices.min(axis=0) + vertices.max(axis=0)) / 2, 1.0)
        offset_m = (np.asarray(lying.world_from_body) @ centre)[:2] - target[:2]
        error_mm = float(np.linalg.norm(offset_m) * 1000)
        entry["placed_error_mm"] = round(error_mm, 2)
        entry["placed_offset_mm"] = [round(float(v), 1) for v in offset_m * 1000]
        entry["target_in_world"] = [round(float(v), 4) for v in target]
        occupied = np.vstack([occupied, xy[None]])
        say(f"{body.name}: placed {error_mm:.1f} mm from its target; handled in {entry['handling_time_s']:.1f} s "
            f"(robot {entry['robot_time_s']:.1f} s, compute {entry['compute_time_s']:.1f} s)")  # fmt: skip
    entries = report["objects"]
    placed = [e for e in entries if e["placed_error_mm"] is not None]
    handling = [e["handling_time_s"] for e in entries if e["handling_time_s"] is not None]
    report["totals"] = {
        "objects": len(entries),
        "detected": sum(e["detect_error_mm"] is not None for e in entries),
        "picked": sum(e["picked"] for e in entries),
        "placed": len(placed),
        "placed_within_10_mm": sum(e["placed_error_mm"] <= 10.0 for e in placed),
        "median_handling_time_s": float(np.median(handling)) if handling else None,
        "robot_time_s": round(sum(e["robot_time_s"] for e in entries), 2),
        "compute_time_s": round(sum(e["compute_time_s"] for e in entries), 2),
    }
    return report


def run_demo(
    *,
    seed: int = 0,
    objects: int = 3,
    report_path: Path | None = None,
    say: Callable[[str], None] = print,
    truth: bool = False,
    in_process: bool = False,
) -> dict:
    """Run the demo; returns (and writes, if asked) the report. ``truth``: true poses as detections.

    ``in_process``: every service on one InMemoryBus in this process (else processes and a
    router). DemoError when a service dies or does not come up.
    """
    previous = signal.getsignal(signal.SIGTERM)
    if previous is signal.SIG_DFL:  # SIGTERM ends the demo through its finally (children stopped)
        signal.signal(signal.SIGTERM, _terminate)
    try:
        with tempfile.TemporaryDirectory(prefix="telepick-demo-") as workdir:
            report = asyncio.run(_demo(seed, objects, say, Path(workdir), truth, in_process))
    finally:
        if previous is signal.SIG_DFL:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
    totals = report["totals"]
    say(f"done: {totals['placed_within_10_mm']}/{totals['objects']} placed within 10 mm, "
        f"median handling {totals['median_handling_time_s']} s")  # fmt: skip
    if report_path is not None:
        Path(report_path).write_text(json.dumps(report, indent=2) + "\n")
    return report
