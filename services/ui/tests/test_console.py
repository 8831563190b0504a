"""The console's bus side on the in-memory bus: what the buttons send, what the page gets."""

from __future__ import annotations

import asyncio
import json
import time
from typing import Any

import numpy as np

from telepick import keys
from telepick.bus import InMemoryBus, Request
from telepick.messages import (
    Detection,
    Detections,
    FrameStats,
    Mesh,
    ObjectTemplate,
    PointCloud,
    StopCommand,
)
from telepick.ui.config import UiSettings
from telepick.ui.console import Console, Outbox, plain_error
from telepick.ui.display import unpack_frame


async def _drain(box: Outbox, timeout_s: float = 0.2) -> list[Any]:
    out: list[Any] = []
    while True:
        try:
            item = await asyncio.wait_for(box.get(), timeout_s)
        except TimeoutError:
            return out
        out.append(unpack_frame(item)[0] if isinstance(item, bytes) else json.loads(item))


def _table_with_box() -> PointCloud:
    """A table top (z = 0.4) with a 6 cm cube on it at (0.1, 0.05)."""
    rng = np.random.default_rng(1)
    table = np.c_[rng.uniform(-0.5, 0.5, 40_000), rng.uniform(-0.4, 0.4, 40_000), np.full(40_000, 0.4)]
    faces = []
    for axis in range(3):
        for side in (-0.03, 0.03):
            face = rng.uniform(-0.03, 0.03, (1500, 3))
            face[:, axis] = side
            faces.append(face)
    cube = np.concatenate(faces) + [0.1, 0.05, 0.43]
    points = np.concatenate([table, cube]).astype(np.float32)
    return PointCloud(stamp_nanos=time.time_ns(), points=points, colours=np.full((len(points), 3), 128, np.uint8))


def test_stop_publishes_at_once_and_ends_the_running_task() -> None:
    async def main() -> None:
        bus = InMemoryBus()
        console = Console(UiSettings(), bus)
        stops = bus.subscribe(keys.robot_stop("c1"), StopCommand)
        console.alive["fusion"] = True
        release = asyncio.Event()

        async def slow_mesh(request: Request) -> None:
            await release.wait()

        bus.serve(keys.fusion_mesh("c1"), slow_mesh)
        job = asyncio.create_task(console.handle({"cmd": "reconstruct"}))
        await asyncio.sleep(0.1)
        assert console.task is not None and console.task.name == "Reconstruction"
        await console.handle({"cmd": "stop"})
        stop = await stops.next(1.0)
        assert "Stop" in stop.reason
        await asyncio.wait_for(job, 2.0)
        assert console.task is None
        assert any("stopped" in e["text"] for e in console.activity)
        release.set()

    asyncio.run(main())


def test_reconstruction_takes_the_published_mesh_when_the_reply_is_lost() -> None:
    async def main() -> None:
        bus = InMemoryBus()
        console = Console(UiSettings(), bus)
        runner = asyncio.create_task(console.run())
        await asyncio.sleep(0.05)
        console.alive["fusion"] = True
        vertices = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]], np.float32)
        triangles = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]], np.int32)

        async def reply_lost(request: Request) -> None:  # publishes the mesh, its reply never comes
            await asyncio.sleep(0.2)
            bus.publish(keys.fusion_mesh("c1"), Mesh(stamp_nanos=7, vertices=vertices, triangles=triangles))

        bus.serve(keys.fusion_mesh("c1"), reply_lost)
        await asyncio.wait_for(console.handle({"cmd": "reconstruct"}), 5.0)
        assert console.mesh_stamp == 7 and console.mesh_frame is not None
        assert any("Reconstruction done: a mesh of 4 triangles" in e["text"] for e in console.activity)
        runner.cancel()

    asyncio.run(main())


def test_page_gets_model_detections_and_status() -> None:
    async def main() -> None:
        bus = InMemoryBus()
        settings = UiSettings(display={"max_points": 5_000})
        console = Console(settings, bus)
        runner = asyncio.create_task(console.run())
        await asyncio.sleep(0.05)
        box = console.attach()

        async def template(request: Request) -> ObjectTemplate:
            return ObjectTemplate(stamp_nanos=1, name="cube", points=np.zeros((10, 3), np.float32))

        bus.serve(keys.objectdb_object("c1", "*"), template)
        bus.publish(keys.fusion_cloud("c1"), _table_with_box())
        for i in range(3):
            bus.publish(keys.fusion_frame("c1"), FrameStats(stamp_nanos=i + 1, sequence=i, ok=True, fitness=0.8, inlier_rmse_m=0.004))
            await asyncio.sleep(0.05)
        pose = np.eye(4)
        bus.publish(
            keys.detector_detections("c1"),
            Detections(stamp_nanos=5, detections=[Detection(
                instance_id="cube#1", name="cube", world_from_object=pose, score=3.0, fitness=0.9, rmse_m=0.002,
                bbox_min_m=np.zeros(3), bbox_max_m=np.ones(3),
            )]),
        )  # fmt: skip
        await asyncio.sleep(0.4)
        items = await _drain(box)
        kinds = {i["type"] for i in items}
        assert {"hello", "cloud", "detections", "template", "status"} <= kinds
        cloud = next(i for i in items if i["type"] == "cloud")
        assert cloud["total"] == 49_000 and cloud["shown"] <= 5_000
        found = next(i for i in items if i["type"] == "detections")
        assert found["items"][0]["id"] == "cube#1" and len(found["items"][0]["pose"]) == 16
        status = next(i for i in reversed(items) if i["type"] == "status")
        assert status["fusion"]["frames"] == 3 and status["fusion"]["rmse_mm"] == 4.0
        assert status["fusion"]["rate_hz"] > 1
        runner.cancel()

    asyncio.run(main())


def test_select_segments_the_click_and_stores_a_template() -> None:
    async def main() -> None:
        bus = InMemoryBus()
        console = Console(UiSettings(), bus)
        console.alive["objectdb"] = True
        console.on_cloud(_table_with_box())
        stored: list[ObjectTemplate] = []

        async def put(request: Request) -> ObjectTemplate:
            template = request.decode(ObjectTemplate)
            stored.append(template)
            return template

        bus.serve(keys.objectdb_object("c1", "*"), put)
        await console.handle({"cmd": "select", "name": "cube_a", "material": "steel", "colour": "grey", "point": [0.1, 0.05, 0.46]})
        assert len(stored) == 1, [e["text"] for e in console.activity]
        template = stored[0]
        assert template.name == "cube_a" and template.material == "steel" and template.colour == "grey"
        extent = np.ptp(np.asarray(template.points), axis=0)
        assert np.all(extent < 0.08) and np.all(extent > 0.04)  # the cube, without the table
        # a name with a space is refused in plain words, nothing stored
        await console.handle({"cmd": "select", "name": "bad name", "point": [0.1, 0.05, 0.46]})
        assert len(stored) == 1
        assert "letters, digits" in console.activity[-1]["text"]

    asyncio.run(main())


def test_requests_to_missing_services_fail_in_plain_words() -> None:
    async def main() -> None:
        console = Console(UiSettings(), InMemoryBus())
        await console.handle({"cmd": "initialize"})
        assert console.activity[-1]["text"] == "Initialization failed: The detector service is not running"
        await console.handle({"cmd": "pick", "instance_id": "x#1"})
        assert "pick list" in console.activity[-1]["text"]
        await console.handle({"cmd": "place"})
        assert "click a surface" in console.activity[-1]["text"].lower()
        await console.handle({"cmd": "bogus"})
        assert console.activity[-1]["level"] == "error"

    asyncio.run(main())


def test_plain_error_drops_the_key_and_internal_prefix() -> None:
    from telepick.errors import QueryError

    error = QueryError("telepick/c1/detector/initialize: no model of the cell yet: scan first")
    assert plain_error(error) == "No model of the cell yet: scan first"
    assert plain_error(QueryError("telepick/c1/fusion/mesh: internal error: boom")) == "Boom"


def test_pick_and_place_ask_the_planner_and_the_right_view_follows() -> None:
    from telepick.messages import PickRequest, PlaceRequest, PlanProgress

    async def main() -> None:
        bus = InMemoryBus()
        console = Console(UiSettings(), bus)
        console.alive["planner"] = True
        placed_at = np.eye(4)
        placed_at[:3, 3] = [0.2, -0.1, 0.43]
        asked: list[Any] = []

        async def pick(request: Request) -> Any:
            asked.append(request.decode(PickRequest))
            yield PlanProgress(stamp_nanos=1, action="pick", step="approach", state="running")
            yield PlanProgress(stamp_nanos=2, action="pick", state="succeeded")

        async def place(request: Request) -> Any:
            asked.append(request.decode(PlaceRequest))
            if len(asked) > 2:
                yield PlanProgress(stamp_nanos=4, action="place", state="failed", message="no free surface below the target")
            else:
                yield PlanProgress(stamp_nanos=3, action="place", state="succeeded", world_from_object=placed_at)

        bus.serve(keys.planner_pick("c1"), pick)
        bus.serve(keys.planner_place("c1"), place)
        console.on_detections(Detections(stamp_nanos=5, detections=[Detection(
            instance_id="cube#1", name="cube", world_from_object=np.eye(4), score=3.0, fitness=0.9, rmse_m=0.002,
            bbox_min_m=np.full(3, -0.03), bbox_max_m=np.full(3, 0.03),
        )]))  # fmt: skip
        await console.handle({"cmd": "pick", "instance_id": "cube#1"})
        assert console.activity[-1]["text"] == "Picked cube#1.", console.activity[-1]
        await console.handle({"cmd": "place", "target": [0.2, -0.1, 0.4]})
        assert console.activity[-1]["text"].startswith("Placed cube#1 at (0.200, -0.100, 0.400)")
        assert asked[0].instance_id == "cube#1" and np.allclose(asked[1].target_in_world, [0.2, -0.1, 0.4])
        moved = console.detections.detections[0]
        assert np.allclose(moved.world_from_object, placed_at)
        assert np.allclose(moved.bbox_min_m, [0.17, -0.13, 0.40]) and np.allclose(moved.bbox_max_m, [0.23, -0.07, 0.46])

        # a failed place says why, in plain words, and leaves the instance where it was
        await console.handle({"cmd": "place", "target": [0.3, 0.0, 0.4]})
        assert console.activity[-1]["text"] == "Place failed: No free surface below the target"
        assert np.allclose(console.detections.detections[0].world_from_object, placed_at)

    asyncio.run(main())
