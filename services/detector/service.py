"""The detector service: detect the library's templates in the fused model, scaled out.

| key | model | direction |
|---|---|---|
| ``fusion/cloud`` | PointCloud | in: a new model (detects when ``detect_on_new_model``) |
| ``objectdb/change`` | ObjectChange | in: forget a changed template's prepared form |
| ``objectdb/list``, ``objectdb/objects/<name>`` | ObjectList, ObjectTemplate | queried |
| ``detector/initialize`` | DetectRequest -> Detections | queryable: detect now (latest model, or the request's cloud) |
| ``detector/detections`` | Detections | out after every detection; queryable: the latest |
| ``detector/worker/<instance>`` | liveliness token | this instance is up and takes shares |
| ``detector/share/<instance>`` | DetectRequest -> Detections | queryable: one share of a request |

Scale-out: the instance that gets a request (a new model, an ``initialize``) is its coordinator.
It finds the live instances through their worker tokens, deals the request's templates out by
cost (each template's ``Detector.template_cost``, from its size, its descriptor support and
whether it is round about an axis: the dearest first, each to the instance with the least work
so far, then evened out by moves and swaps: ``sharing.deal``; sorted names, sorted instances,
itself included), sends each peer its share and the request's working voxel (finer for small
templates: ``DetectionConfig.for_parts``, from all of the request's) and works on its own
meanwhile. A peer's reply holds its share's per-template instances before conflicts between
templates are settled; the coordinator re-verifies each of them on its own copy of the scene
(deterministic: the same scene, template and pose give the same instance) and settles all
conflicts at once, so the merged result is the same as one instance's. A peer whose token
disappears, whose reply is an error or that does not answer within ``share_timeout_s`` has its
share redone by the coordinator.

Only the leader (the first live instance by name) acts on a new model or answers
``initialize``; every instance keeps the latest published Detections and answers queries for
them. Templates are prepared once and kept until the library says they changed. Detection runs in a
worker thread so the loop keeps answering; within it, ``detection.workers`` threads share the
templates (default 2, the same result as 1), and its k-d tree queries and ray casts take no
more threads than that. Deployed as one instance per core, set it to 1
(``TELEPICK_DETECTOR_DETECTION__WORKERS=1``): the instances then share the cores, one each.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import time
import uuid
from collections.abc import Callable

import numpy as np

from telepick import keys
from telepick.bus import Bus, Request
from telepick.errors import InputError, QueryError
from telepick.messages import Detection, Detections, ObjectTemplate, PointCloud
from telepick.messages.detector import DetectRequest
from telepick.messages.objectdb import ObjectChange, ObjectList

from .config import DetectorSettings, part_diameter
from .detector import Detector, Found, PreparedScene, PreparedTemplate
from .sharing import deal

__all__ = ["Settings", "deal", "run", "to_detections"]

Settings = DetectorSettings

log = logging.getLogger("telepick.detector")


def to_detections(found: list, *, stamp_nanos: int, model_stamp_nanos: int, frame_id: str) -> Detections:
    """The bus message of a list of :class:`~telepick.detector.detector.Found`."""
    counts: dict[str, int] = {}
    items = []
    for f in found:
        counts[f.name] = counts.get(f.name, 0) + 1
        items.append(
            Detection(
                instance_id=f"{f.name}#{counts[f.name]}",
                name=f.name,
                world_from_object=np.asarray(f.scene_from_model, dtype=np.float64),
                score=float(f.score),
                fitness=float(min(max(f.fitness, 0.0), 1.0)),
                rmse_m=float(f.rmse_m),
                bbox_min_m=np.asarray(f.bbox_min, dtype=np.float64),
                bbox_max_m=np.asarray(f.bbox_max, dtype=np.float64),
            )
        )
    return Detections(stamp_nanos=stamp_nanos, frame_id=frame_id, model_stamp_nanos=model_stamp_nanos, detections=items)


def _instance_name(settings: Settings) -> str:
    name = settings.instance or f"{socket.gethostname()}-{os.getpid()}"
    return "".join(ch if ch.isalnum() or ch in "_-." else "-" for ch in name.lower()).strip("-.") or "detector"


def _scene_of(detector: Detector, cloud: PointCloud) -> PreparedScene:
    return detector.prepare_scene(
        np.asarray(cloud.points, dtype=np.float64), colours=cloud.colours,
        normals=None if cloud.normals is None else np.asarray(cloud.normals, dtype=np.float64),
    )  # fmt: skip


async def run(settings: Settings, bus: Bus) -> None:
    """Serve detections (and shares of peers' requests) until cancelled."""
    cell = settings.bus.cell
    me = _instance_name(settings)
    detector = Detector(settings.detection)  # costs templates; detects at voxel_m
    detectors = {settings.detection.voxel_m: detector}  # by working voxel (a request's: see for_parts)
    prepared: dict[tuple[float, str], PreparedTemplate] = {}  # by (working voxel, name)
    light: dict[tuple[float, str], PreparedTemplate] = {}
    latest: dict[str, object] = {"model": None, "detections": None}
    scenes: dict[tuple, PreparedScene] = {}  # the last scene prepared (shares of one request reuse it)
    lock = asyncio.Lock()
    timeout = settings.scale_out.share_timeout_s

    costs: dict[str, float] = {}  # relative work per template (Detector.template_cost), kept until it changes
    fetched: dict[str, ObjectTemplate] = {}  # templates fetched to cost or size them, until prepared
    diameters: dict[str, float] = {}  # of each template's points, kept until it changes

    async def fetch(name: str) -> ObjectTemplate:
        if name in fetched:
            return fetched[name]
        async for template in bus.query(keys.objectdb_object(cell, name), ObjectTemplate, timeout_s=10.0):
            return template
        raise InputError(f"the object library has no template {name!r}")

    async def measure(names: list[str], into: dict[str, float], of: Callable[[np.ndarray], float]) -> None:
        """``into[name] = of(points)`` for each template not measured yet (fetched once; one the
        library lacks is left out: its share fails where it is prepared, as it would have)."""
        for name in sorted(set(names) - into.keys()):
            try:
                template = fetched[name] = await fetch(name)
            except (InputError, QueryError):
                continue
            into[name] = await asyncio.to_thread(of, np.asarray(template.points))

    async def costs_of(names: list[str]) -> dict[str, float]:
        """Each template's cost (a template the library lacks costs 1)."""
        await measure(names, costs, detector.template_cost)
        return {name: costs.get(name, 1.0) for name in names}

    async def voxel_of(names: list[str]) -> float:
        """The request's working voxel (finer for small templates: DetectionConfig.for_parts)."""
        await measure(names, diameters, part_diameter)
        return settings.detection.for_parts(diameters[n] for n in names if n in diameters).voxel_m

    def detector_at(voxel: float) -> Detector:
        if voxel not in detectors:
            detectors[voxel] = Detector(settings.detection.model_copy(update={"voxel_m": voxel}))
        return detectors[voxel]

    async def library_names() -> list[str]:
        async for listing in bus.query(keys.objectdb_list(cell), ObjectList, timeout_s=5.0):
            return sorted(o.name for o in listing.objects)
        raise InputError("the object library did not answer")

    async def templates_of(names: list[str], voxel: float, *, describe: bool = True) -> list[PreparedTemplate]:
        store = prepared if describe else light
        out = []
        for name in names:
            key = (voxel, name)
            if key not in store and key in prepared:
                out.append(prepared[key])  # a described template verifies as well
                continue
            if key not in store:
                template = await fetch(name)
                store[key] = await asyncio.to_thread(_prepare, detector_at(voxel), template, describe)
                if key in prepared:
                    fetched.pop(name, None)  # prepared in full: nothing else needs it
            out.append(store[key])
        return out

    def scene_for(cloud: PointCloud, voxel: float) -> PreparedScene:
        key = (cloud.stamp_nanos, cloud.frame_id, len(cloud.points), voxel)
        if key not in scenes:
            scenes.clear()
            scenes[key] = _scene_of(detector_at(voxel), cloud)
        return scenes[key]

    async def local_share(cloud: PointCloud, names: list[str], voxel: float) -> list[Found]:
        templates = await templates_of(names, voxel)
        return await asyncio.to_thread(lambda: detector_at(voxel).candidates(scene_for(cloud, voxel), templates))

    async def peer_share(peer: str, request: DetectRequest) -> list[tuple[str, np.ndarray]] | None:
        """The peer's instances as (name, pose), or None when it died, failed or timed out."""
        watch = bus.watch_liveliness(keys.detector_worker(cell, peer))

        async def gone() -> None:
            async for change in watch:
                if not change.alive:
                    return
            await asyncio.Event().wait()  # the watch ended: leave it to the timeout

        async def answer() -> list[tuple[str, np.ndarray]] | None:
            async for reply in bus.query(keys.detector_share(cell, peer), Detections, payload=request, timeout_s=timeout):
                return [(d.name, np.asarray(d.world_from_object, dtype=np.float64)) for d in reply.detections]
            return None

        tasks = [asyncio.ensure_future(answer()), asyncio.ensure_future(gone())]
        try:
            done, _ = await asyncio.wait(tasks, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            if tasks[0] in done:
                return tasks[0].result()
            return None
        except QueryError as error:
            log.warning("peer %s failed its share: %s", peer, error)
            return None
        finally:
            for task in tasks:
                task.cancel()
            watch.close()

    async def detect(cloud: PointCloud, names: list[str]) -> Detections:
        async with lock:
            names = names or await library_names()
            if not names:
                raise InputError("the object library has no templates to search for")
            peers = [k.rsplit("/", 1)[-1] for k in await bus.alive(keys.detector_worker(cell), timeout_s=settings.scale_out.discovery_timeout_s)]
            shares = deal(names, [*peers, me], await costs_of(names) if set(peers) - {me} else None)
            voxel = await voxel_of(names)
            request_id = uuid.uuid4().hex
            remote = {
                peer: asyncio.ensure_future(peer_share(peer, DetectRequest(
                    stamp_nanos=time.time_ns(), request_id=request_id, templates=share, cloud=cloud, voxel_m=voxel,
                )))  # fmt: skip
                for peer, share in shares.items()
                if peer != me and share
            }
            found: dict[str, list[Found]] = {}
            own = await local_share(cloud, shares.get(me, []), voxel)
            for f in own:
                found.setdefault(f.name, []).append(f)
            for peer, task in remote.items():
                result = await task
                if result is None:  # dead, failed or too slow: its share is redone here
                    log.warning("redoing the share of detector %s (%d templates)", peer, len(shares[peer]))
                    for f in await local_share(cloud, shares[peer], voxel):
                        found.setdefault(f.name, []).append(f)
                    continue
                names_found = sorted({n for n, _ in result})
                checkers = {t.name: t for t in await templates_of(names_found, voxel, describe=False)}
                scene = scene_for(cloud, voxel)
                for name, pose in result:
                    instance = await asyncio.to_thread(detector_at(voxel).verify_pose, scene, checkers[name], pose)
                    if instance is not None:
                        found.setdefault(name, []).append(instance)
            # Conflicts between templates settled at once, in the request's template order.
            merged = detector_at(voxel).resolve([f for name in sorted(names) for f in found.get(name, [])])
            message = to_detections(merged, stamp_nanos=time.time_ns(), model_stamp_nanos=cloud.stamp_nanos, frame_id=cloud.frame_id)
            latest["detections"] = message
            bus.publish(keys.detector_detections(cell), message)
            log.info("%d instances of %d templates in a %d-point model (%d instances)", len(merged), len(names),
                     len(cloud.points), len([s for s in shares.values() if s]))  # fmt: skip
            return message

    async def coordinator() -> bool:
        """Whether this instance leads (the first live one by name): the others take shares."""
        live = [k.rsplit("/", 1)[-1] for k in await bus.alive(keys.detector_worker(cell), timeout_s=settings.scale_out.discovery_timeout_s)]
        return min([*live, me]) == me

    async def on_initialize(request: Request) -> Detections | None:
        if not await coordinator():
            return None
        wanted = request.decode(DetectRequest) if request.payload is not None else DetectRequest(stamp_nanos=time.time_ns())
        cloud = wanted.cloud or latest["model"]
        if cloud is None:
            raise InputError("no model of the cell yet: scan first (or send a cloud)")
        return await detect(cloud, list(wanted.templates))  # type: ignore[arg-type]

    async def on_share(request: Request) -> Detections:
        wanted = request.decode(DetectRequest)
        if wanted.cloud is None:
            raise InputError("a share needs the cloud")
        voxel = wanted.voxel_m or settings.detection.voxel_m
        found = await local_share(wanted.cloud, list(wanted.templates), voxel)
        return to_detections(found, stamp_nanos=time.time_ns(), model_stamp_nanos=wanted.cloud.stamp_nanos, frame_id=wanted.cloud.frame_id)

    async def on_latest(request: Request) -> Detections | None:
        return latest["detections"]  # type: ignore[return-value]

    async def models() -> None:
        async for cloud in bus.subscribe(keys.fusion_cloud(cell), PointCloud):
            latest["model"] = cloud
            if settings.detect_on_new_model and await coordinator():
                try:
                    await detect(cloud, [])
                except (InputError, QueryError) as error:
                    log.warning("no detection on the new model: %s", error)
                except Exception:
                    log.exception("detection failed")

    async def published() -> None:
        """Keep the latest detections of whichever instance led (any instance answers)."""
        async for message in bus.subscribe(keys.detector_detections(cell), Detections):
            latest["detections"] = message

    async def changes() -> None:
        async for change in bus.subscribe(keys.objectdb_change(cell), ObjectChange):
            for store in (prepared, light):
                for key in [k for k in store if k[1] == change.name]:
                    del store[key]
            costs.pop(change.name, None)
            fetched.pop(change.name, None)
            diameters.pop(change.name, None)

    tokens: list = [
        bus.serve(keys.detector_initialize(cell), on_initialize),
        bus.serve(keys.detector_detections(cell), on_latest),
        bus.serve(keys.detector_share(cell, me), on_share),
    ]
    tokens.append(bus.declare_token(keys.detector_worker(cell, me)))
    try:
        await asyncio.gather(models(), changes(), published())
    finally:
        for token in tokens:
            _undeclare(token.undeclare)


def _undeclare(undeclare: Callable[[], object]) -> None:
    try:
        undeclare()
    except Exception:  # a closed session: nothing left to undeclare
        log.debug("undeclare failed", exc_info=True)


def _prepare(detector: Detector, template: ObjectTemplate, describe: bool = True) -> PreparedTemplate:
    return detector.prepare_template(
        template.name,
        np.asarray(template.points, dtype=np.float64),
        normals=None if template.normals is None else np.asarray(template.normals, dtype=np.float64),
        colours=template.colours,
        describe=describe,
        mesh=None if template.mesh_vertices is None else (template.mesh_vertices, template.mesh_triangles),
    )
