"""The detector service: detect the library's templates in the fused model.

| key | model | direction |
|---|---|---|
| ``fusion/cloud`` | PointCloud | in: a new model (detects when ``detect_on_new_model``) |
| ``objectdb/change`` | ObjectChange | in: forget a changed template's prepared form |
| ``objectdb/list``, ``objectdb/objects/<name>`` | ObjectList, ObjectTemplate | queried |
| ``detector/initialize`` | DetectRequest -> Detections | queryable: detect now (latest model, or the request's cloud) |
| ``detector/detections`` | Detections | out after every detection; queryable: the latest |

Templates are prepared once and kept until the library says they changed. Detection runs in a
worker thread so the loop keeps answering. Not yet here: sharing a request's templates among
several live detector instances (scale-out).
"""

from __future__ import annotations

import asyncio
import logging
import time

import numpy as np

from telepick import keys
from telepick.bus import Bus, Request
from telepick.errors import InputError, QueryError
from telepick.messages import Detection, Detections, ObjectTemplate, PointCloud
from telepick.messages.detector import DetectRequest
from telepick.messages.objectdb import ObjectChange, ObjectList

from .config import DetectorSettings
from .detector import Detector, PreparedTemplate

__all__ = ["Settings", "run", "to_detections"]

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


async def run(settings: Settings, bus: Bus) -> None:
    """Serve detections until cancelled."""
    cell = settings.bus.cell
    detector = Detector(settings.detection)
    prepared: dict[str, tuple[int, PreparedTemplate]] = {}
    latest: dict[str, object] = {"model": None, "detections": None}
    lock = asyncio.Lock()

    async def library(names: list[str]) -> list[PreparedTemplate]:
        if not names:
            async for listing in bus.query(keys.objectdb_list(cell), ObjectList, timeout_s=5.0):
                names = [o.name for o in listing.objects]
                break
        out = []
        for name in names:
            if name not in prepared:
                async for template in bus.query(keys.objectdb_object(cell, name), ObjectTemplate, timeout_s=10.0):
                    prepared[name] = (template.version, await asyncio.to_thread(_prepare, detector, template))
                    break
            if name in prepared:
                out.append(prepared[name][1])
        return out

    async def detect(cloud: PointCloud, names: list[str]) -> Detections:
        async with lock:
            templates = await library(names)
            if not templates:
                raise InputError("the object library has no templates to search for")
            found = await asyncio.to_thread(
                lambda: detector.detect(
                    detector.prepare_scene(
                        np.asarray(cloud.points, dtype=np.float64), colours=cloud.colours,
                        normals=None if cloud.normals is None else np.asarray(cloud.normals, dtype=np.float64),
                    ),
                    templates,
                )
            )  # fmt: skip
            message = to_detections(found, stamp_nanos=time.time_ns(), model_stamp_nanos=cloud.stamp_nanos, frame_id=cloud.frame_id)
            latest["detections"] = message
            bus.publish(keys.detector_detections(cell), message)
            log.info("%d instances of %d templates in a %d-point model", len(found), len(templates), len(cloud.points))
            return message

    async def on_initialize(request: Request) -> Detections:
        wanted = request.decode(DetectRequest) if request.payload is not None else DetectRequest(stamp_nanos=time.time_ns())
        cloud = wanted.cloud or latest["model"]
        if cloud is None:
            raise InputError("no model of the cell yet: scan first (or send a cloud)")
        return await detect(cloud, list(wanted.templates))  # type: ignore[arg-type]

    async def on_latest(request: Request) -> Detections | None:
        return latest["detections"]  # type: ignore[return-value]

    async def models() -> None:
        async for cloud in bus.subscribe(keys.fusion_cloud(cell), PointCloud):
            latest["model"] = cloud
            if settings.detect_on_new_model:
                try:
                    await detect(cloud, [])
                except (InputError, QueryError) as error:
                    log.warning("no detection on the new model: %s", error)
                except Exception:
                    log.exception("detection failed")

    async def changes() -> None:
        async for change in bus.subscribe(keys.objectdb_change(cell), ObjectChange):
            prepared.pop(change.name, None)

    tokens = [bus.serve(keys.detector_initialize(cell), on_initialize), bus.serve(keys.detector_detections(cell), on_latest)]
    try:
        await asyncio.gather(models(), changes())
    finally:
        for token in tokens:
            token.undeclare()


def _prepare(detector: Detector, template: ObjectTemplate) -> PreparedTemplate:
    return detector.prepare_template(
        template.name,
        np.asarray(template.points, dtype=np.float64),
        normals=None if template.normals is None else np.asarray(template.normals, dtype=np.float64),
        colours=template.colours,
    )
