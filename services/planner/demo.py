"""``telepick demo``: the operator's whole workflow on the twin, headless, scored on its ground truth.

Every service runs in this process on one :class:`~telepick.bus.InMemoryBus` (the same
``service.run`` code ``telepick up`` starts, without a router or processes, which keeps it fast
and free of ports): robot (``sim`` driver, the seed's cell), capture (``sim`` camera), fusion,
objectdb (a temporary library), detector and planner. Then:

1. the templates of the twin's objects go into objectdb;
2. **scan**: the robot drives the default scan path while capture renders and fusion fuses;
3. **mesh**: fusion's Screened Poisson of the model; **detect**: ``detector/initialize``;
4. for every object: **pick** it by its detected instance, **place** it at a free target on the
   table (chosen on the cell model), and check in ``sim/world`` where it really lies.

The report (``--report``): per object ``name``, ``detect_error_mm``/``deg`` (detected vs true
pose; null when not detected), ``picked``, ``placed_error_mm`` (where it lies vs where it was
meant to lie), ``robot_time_s``, ``compute_time_s``, ``handling_time_s`` (pick request to the
object released at its target), plus totals.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import tempfile
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np

from telepick import keys
from telepick.bus import InMemoryBus
from telepick.messages import Detections, ObjectTemplate, PointCloud
from telepick.messages.detector import DetectRequest
from telepick.messages.planner import PickRequest, PlaceRequest, PlanProgress
from telepick.messages.robot_sim import World

__all__ = ["choose_target", "pose_errors", "run_demo"]

log = logging.getLogger("telepick.demo")


def pose_errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Translation (mm) and rotation (deg) between two poses."""
    translation = float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3]) * 1000)
    rotation = estimate[:3, :3].T @ truth[:3, :3]
    angle = float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0))))
    return translation, angle


def choose_target(
    occupied_xy: np.ndarray,
    *,
    radius_m: float,
    avoid_xy: list[np.ndarray],
    rng: np.random.Generator,
    table_half_m: tuple[float, float] = (0.6, 0.4),
    reach_m: float = 0.40,
    clearance_m: float = 0.03,
) -> np.ndarray | None:
    """A free place on the table: no cell-model point within the object's radius + clearance."""
    from scipy.spatial import cKDTree

    tree = cKDTree(occupied_xy) if len(occupied_xy) else None
    candidates = rng.uniform([-reach_m, -reach_m], [reach_m, reach_m], (400, 2))
    candidates = candidates[np.linalg.norm(candidates, axis=1) <= reach_m]
    margin = radius_m + 0.06
    inside = (np.abs(candidates[:, 0]) <= table_half_m[0] - margin) & (np.abs(candidates[:, 1]) <= table_half_m[1] - margin)
    for xy in candidates[inside]:
        if tree is not None and tree.query_ball_point(xy, radius_m + clearance_m):
            continue
        if any(np.linalg.norm(xy - other) < 0.1 for other in avoid_xy):
            continue
        return xy
    return None


async def _first(bus: InMemoryBus, key: str, model: type, **kwargs: Any) -> Any:
    async for reply in bus.query(key, model, **kwargs):
        return reply
    return None


async def _request(bus: InMemoryBus, key: str, payload: Any, timeout_s: float, say: Callable[[str], None]) -> PlanProgress | None:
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


async def _demo(seed: int, objects: int, say: Callable[[str], None], workdir: Path, truth: bool = False) -> dict:
    from telepick.capture import service as capture_service
    from telepick.capture.config import CaptureSettings
    from telepick.detector import service as detector_service
    from telepick.detector.config import DetectorSettings
    from telepick.fusion import service as fusion_service
    from telepick.fusion.config import FusionSettings
    from telepick.objectdb import service as objectdb_service
    from telepick.objectdb.config import ObjectDbSettings
    from telepick.objectdb.files import template_from_file
    from telepick.robot import service as robot_service
    from telepick.robot.assets import asset_path
    from telepick.robot.cli import run_scan
    from telepick.robot.config import RobotSettings

    from . import service as planner_service
    from .config import PlannerSettings

    bus = InMemoryBus()
    robot = RobotSettings()
    robot = robot.model_copy(update={"sim": robot.sim.model_copy(update={"world": robot.sim.world.model_copy(update={"seed": seed, "object_count": objects})})})
    tasks: dict[str, asyncio.Task] = {}

    def start(name: str, coro: Awaitable[None]) -> None:
        tasks[name] = asyncio.create_task(coro, name=name)  # type: ignore[arg-type]

    start("robot", robot_service.run(robot, bus))
    start("objectdb", objectdb_service.run(ObjectDbSettings(database_path=workdir / "objects.sqlite"), bus))
    start("fusion", fusion_service.run(FusionSettings(), bus))
    if not truth:
        start("detector", detector_service.run(DetectorSettings(detect_on_new_model=False), bus))
    start("planner", planner_service.run(PlannerSettings(), bus))
    report: dict[str, Any] = {"seed": seed, "detections": "truth" if truth else "detector", "objects": []}
    try:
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
        start("capture", capture_service.run(CaptureSettings(), bus))
        await run_scan(bus, speed=0.25, timeout_s=20.0)
        tasks.pop("capture").cancel()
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
            xy = choose_target(occupied[own], radius_m=radius, avoid_xy=[truth[:2, 3], *placed_xy], rng=rng)
            if xy is None:
                entry["error"] = "no free target on the table"
                continue
            placed_xy.append(xy)
            target = np.array([xy[0], xy[1], 0.40])
            place = await _request(bus, keys.planner_place(bus.cell), PlaceRequest(stamp_nanos=time.time_ns(), target_in_world=target), 120.0, say)
            entry["robot_time_s"] = round(pick.robot_time_s + (place.robot_time_s if place else 0.0), 2)
            entry["compute_time_s"] = round(pick.compute_time_s + (place.compute_time_s if place else 0.0), 2)
            if place is None or place.state != "succeeded":
                entry["error"] = "place: " + (place.message if place else "no reply")
                continue
            entry["handling_time_s"] = round(time.perf_counter() - handling_start, 2)
            await asyncio.sleep(0.3)
            now = await bus.subscribe(keys.sim_world(bus.cell), World).next(timeout_s=5.0)
            lying = next(b for b in now.bodies if b.name == body.name)
            expected = np.asarray(place.world_from_object)
            error_mm = float(np.linalg.norm(np.asarray(lying.world_from_body)[:3, 3] - expected[:3, 3]) * 1000)
            entry["placed_error_mm"] = round(error_mm, 2)
            entry["target_in_world"] = [round(float(v), 4) for v in target]
            occupied = np.vstack([occupied, xy[None]])
            say(f"{body.name}: placed {error_mm:.1f} mm from its target; handled in {entry['handling_time_s']:.1f} s "
                f"(robot {entry['robot_time_s']:.1f} s, compute {entry['compute_time_s']:.1f} s)")  # fmt: skip
    finally:
        for task in tasks.values():
            task.cancel()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(asyncio.gather(*tasks.values(), return_exceptions=True), 10.0)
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
    *, seed: int = 0, objects: int = 3, report_path: Path | None = None, say: Callable[[str], None] = print, truth: bool = False
) -> dict:
    """Run the demo; returns (and writes, if asked) the report. ``truth``: true poses as detections."""
    with tempfile.TemporaryDirectory(prefix="telepick-demo-") as workdir:
        report = asyncio.run(_demo(seed, objects, say, Path(workdir), truth))
    totals = report["totals"]
    say(f"done: {totals['placed_within_10_mm']}/{totals['objects']} placed within 10 mm, "
        f"median handling {totals['median_handling_time_s']} s")  # fmt: skip
    if report_path is not None:
        Path(report_path).write_text(json.dumps(report, indent=2) + "\n")
    return report
