"""The detector service on the in-memory bus: a new model -> Detections, the latest on query, and
scale-out (shares among live instances, a dying instance's share redone, merged == one)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from telepick import keys
from telepick.bus import InMemoryBus, Request
from telepick.detector.config import DetectionConfig, DetectorSettings, part_diameter
from telepick.detector.detector import ROUND_EXTRA, Detector
from telepick.detector.service import deal, run
from telepick.messages import Detections, ObjectTemplate, PointCloud
from telepick.messages.detector import DetectRequest
from telepick.objectdb.config import ObjectDbSettings
from telepick.objectdb.files import sample_surface
from telepick.objectdb.service import run as run_objectdb
from telepick.robot.assets import asset_path, object_catalogue, read_mesh

NAMES = ["tless_obj_06", "tless_obj_19", "tless_obj_25"]
CELL = "c1"


def _templates(scale: float = 1.0) -> dict[str, ObjectTemplate]:
    out = {}
    for name in NAMES:
        vertices, triangles = read_mesh(asset_path(object_catalogue()[name]))
        points, normals, _ = sample_surface(vertices * scale, triangles, count=12000, seed=1)
        out[name] = ObjectTemplate(stamp_nanos=1, name=name, points=points.astype(np.float32), normals=normals.astype(np.float32))
    return out


def _scene(scale: float = 1.0) -> tuple[PointCloud, dict[str, np.ndarray]]:
    """The three parts (``scale`` x their size), sampled anew with noise, 25 cm apart at known poses."""
    rng = np.random.default_rng(3)
    clouds, truth = [], {}
    for i, name in enumerate(NAMES):
        vertices, triangles = read_mesh(asset_path(object_catalogue()[name]))
        points, _, _ = sample_surface(vertices * scale, triangles, count=8000, seed=10 + i)
        pose = np.eye(4)
        pose[:3, :3] = Rotation.random(random_state=20 + i).as_matrix()
        pose[:3, 3] = [0.25 * i, 0.0, 0.5]
        clouds.append(points @ pose[:3, :3].T + pose[:3, 3] + rng.normal(0, 3e-4, points.shape))
        truth[name] = pose
    cloud = PointCloud(stamp_nanos=5, frame_id="world", points=np.concatenate(clouds).astype(np.float32))
    return cloud, truth


def _settings(instance: str) -> DetectorSettings:
    settings = DetectorSettings(instance=instance)
    return settings


def _one_detector(config: DetectionConfig, templates: dict[str, ObjectTemplate], cloud: PointCloud) -> list:
    """What one detector finds, straight from the pipeline (the reference for every merge)."""
    detector = Detector(config)
    prepared = [
        detector.prepare_template(n, np.asarray(t.points, float), normals=np.asarray(t.normals, float))
        for n, t in sorted(templates.items())
    ]
    return detector.detect(detector.prepare_scene(np.asarray(cloud.points, float)), prepared)


@pytest.fixture(scope="module")
def data() -> tuple[dict[str, ObjectTemplate], PointCloud, dict[str, np.ndarray], list]:
    templates = _templates()
    cloud, truth = _scene()
    return templates, cloud, truth, _one_detector(_settings("x").detection, templates, cloud)


async def _library(bus: InMemoryBus, tmp_path: Path, templates: dict[str, ObjectTemplate]) -> asyncio.Task:
    settings = ObjectDbSettings(database_path=tmp_path / "lib.sqlite")
    task = asyncio.create_task(run_objectdb(settings, bus))
    await asyncio.sleep(0.05)
    for name, template in templates.items():
        async for _ in bus.query(keys.objectdb_object(CELL, name), ObjectTemplate, payload=template):
            break
    return task


def _same(message: Detections, reference: list) -> None:
    assert [d.name for d in message.detections] == [f.name for f in reference]
    for d, f in zip(message.detections, reference, strict=True):
        assert np.allclose(d.world_from_object, f.scene_from_model, atol=1e-9)


def test_deal_is_round_robin_and_deterministic() -> None:
    assert deal(["d", "a", "c", "b", "e"], ["y", "x"]) == {"x": ["a", "c", "e"], "y": ["b", "d"]}
    assert deal(["a"], ["x", "x"]) == {"x": ["a"]}


def test_deal_balances_costs() -> None:
    # Round-robin would give x = a, c (5 + 3) and y = b, d (1 + 3); by cost the dear one is alone.
    costs = {"a": 5.0, "b": 1.0, "c": 3.0, "d": 3.0}
    assert deal(list(costs), ["y", "x"], costs) == {"x": ["a", "b"], "y": ["c", "d"]}
    assert deal(list(costs), ["y", "x"], costs) == deal(list(reversed(costs)), ["x", "y"], dict(costs))
    # Duplicates are dealt one by one; names without a cost count 1.
    assert deal(["a", "a", "e"], ["x", "y"], {"a": 2.0}) == {"x": ["a", "e"], "y": ["a"]}
    # Dearest first leaves 3 + 2 + 2 against 3 + 2; a swap evens it out to 6 and 6.
    costs = {"a": 3.0, "b": 3.0, "c": 2.0, "d": 2.0, "e": 2.0}
    assert deal(list(costs), ["x", "y"], costs) == {"x": ["c", "d", "e"], "y": ["a", "b"]}
    # Three instances: 5 + 3 + 3 | 5 + 3 | 4 + 4 after dealing; swaps even it out to 9 each.
    costs = {"a": 5.0, "b": 5.0, "c": 4.0, "d": 4.0, "e": 3.0, "f": 3.0, "g": 3.0}
    shares = deal(list(costs), ["x", "y", "z"], costs)
    assert [sum(costs[n] for n in share) for share in shares.values()] == [9.0, 9.0, 9.0]


def test_template_cost_grows_with_size_and_support() -> None:
    detector = Detector()
    rng = np.random.default_rng(0)
    small = rng.uniform(-0.03, 0.03, (4000, 3))
    large = rng.uniform(-0.07, 0.07, (4000, 3))  # more working points and a larger support
    assert 0 < detector.template_cost(small) < detector.template_cost(large)
    assert detector.template_cost(np.zeros((0, 3))) > 0


@pytest.mark.parametrize("name", ["tless_obj_30", "tless_obj_23"])
def test_template_cost_counts_a_round_axis_where_preparation_finds_one(name: str) -> None:
    """A part round about an axis (T-LESS 30) costs ROUND_EXTRA more, for its instances'
    turns about it and their sweep; one that is not (T-LESS 23) nothing more: as its prepared
    form has those turns or not."""
    vertices, triangles = read_mesh(asset_path(object_catalogue()[name]))
    points, normals, _ = sample_surface(vertices, triangles, count=12000, seed=1)
    detector = Detector()
    extra = detector.template_cost(points) - Detector(DetectionConfig(alternative_round_step_deg=0)).template_cost(points)
    rounds = detector.prepare_template(name, points, normals=normals).round_turns
    assert extra == pytest.approx(ROUND_EXTRA if name == "tless_obj_30" else 0.0)
    assert extra == pytest.approx(ROUND_EXTRA if len(rounds) else 0.0)


def test_a_new_model_is_detected_and_the_latest_answers_queries(tmp_path: Path, data) -> None:  # noqa: ANN001
    templates, cloud, truth, reference = data

    async def scenario() -> None:
        bus = InMemoryBus()
        library = await _library(bus, tmp_path, templates)
        detector = asyncio.create_task(run(_settings("a"), bus))
        await asyncio.sleep(0.05)
        published = bus.subscribe(keys.detector_detections(CELL), Detections)
        bus.publish(keys.fusion_cloud(CELL), cloud)
        message = await published.next(90.0)
        assert message.model_stamp_nanos == 5
        assert sorted(d.name for d in message.detections) == NAMES
        for d in message.detections:  # (the pipeline's accuracy is bench's business; 1.5 cm here)
            assert np.linalg.norm(d.world_from_object[:3, 3] - truth[d.name][:3, 3]) < 0.015
        _same(message, reference)
        latest = [m async for m in bus.query(keys.detector_detections(CELL), Detections)]
        assert latest and latest[0].detections == message.detections
        for task in (detector, library):
            task.cancel()
        await asyncio.gather(detector, library, return_exceptions=True)

    asyncio.run(scenario())


def test_two_instances_share_a_request_and_a_dying_one_is_redone(tmp_path: Path, data) -> None:  # noqa: ANN001
    templates, cloud, _, reference = data

    async def scenario() -> None:
        bus = InMemoryBus()
        library = await _library(bus, tmp_path, templates)
        a = asyncio.create_task(run(_settings("a"), bus))
        b = asyncio.create_task(run(_settings("b"), bus))
        await asyncio.sleep(0.05)
        b_share = bus.watch_liveliness(keys.detector_worker(CELL, "b"))  # (b serves its share itself)
        [merged] = [m async for m in bus.query(keys.detector_initialize(CELL), Detections, payload=_request(cloud), timeout_s=120)]
        _same(merged, reference)  # two instances: the same result as one
        b_share.close()

        # A third instance that takes its share and dies without answering: redone by "a".
        requests = _dying_peer(bus, "c")
        [merged] = [m async for m in bus.query(keys.detector_initialize(CELL), Detections, payload=_request(cloud), timeout_s=120)]
        costs = {n: Detector(_settings("a").detection).template_cost(np.asarray(t.points)) for n, t in templates.items()}
        shares = [list(r.templates) for r in requests]
        assert shares == [deal(NAMES, ["a", "b", "c"], costs)["c"]] and shares[0]
        _same(merged, reference)
        for task in (a, b, library):
            task.cancel()
        await asyncio.gather(a, b, library, return_exceptions=True)

    asyncio.run(scenario())


def _request(cloud: PointCloud) -> DetectRequest:
    return DetectRequest(stamp_nanos=7, cloud=cloud)


def _dying_peer(bus: InMemoryBus, name: str) -> list[DetectRequest]:
    """A detector instance that takes its share and is gone without answering (its token
    undeclared); the shares it took, as they come."""
    token = bus.declare_token(keys.detector_worker(CELL, name))
    requests: list[DetectRequest] = []

    async def dying(request: Request) -> Detections:
        requests.append(request.decode(DetectRequest))
        token.undeclare()
        await asyncio.sleep(3600)
        raise AssertionError("unreachable")

    bus.serve(keys.detector_share(CELL, name), dying)
    return requests


def test_a_request_of_small_parts_is_detected_finer_by_every_share(tmp_path: Path) -> None:
    """Parts of 4.5-5.5 cm: the request's working voxel is finer (DetectionConfig.for_parts), the
    share sent to a peer says so, and the merged result is one detector's at that voxel."""
    templates = _templates(scale=0.5)
    cloud, truth = _scene(scale=0.5)
    config = _settings("x").detection
    fine = config.for_parts(part_diameter(t.points) for t in templates.values())
    assert fine.voxel_m < config.voxel_m
    reference = _one_detector(fine, templates, cloud)
    assert sorted(f.name for f in reference) == NAMES
    for f in reference:
        assert np.linalg.norm(f.scene_from_model[:3, 3] - truth[f.name][:3, 3]) < 0.01
    coarse = _one_detector(config, templates, cloud)
    assert len(coarse) != len(reference) or not all(  # (else the voxel would go untested)
        np.allclose(a.scene_from_model, b.scene_from_model, atol=1e-9) for a, b in zip(coarse, reference, strict=True)
    )

    async def scenario() -> None:
        bus = InMemoryBus()
        library = await _library(bus, tmp_path, templates)
        a = asyncio.create_task(run(_settings("a"), bus))
        await asyncio.sleep(0.05)
        shares = _dying_peer(bus, "c")  # its share is redone by "a"
        [merged] = [m async for m in bus.query(keys.detector_initialize(CELL), Detections, payload=_request(cloud), timeout_s=120)]
        assert len(shares) == 1 and shares[0].templates and shares[0].voxel_m == fine.voxel_m
        _same(merged, reference)
        for task in (a, library):
            task.cancel()
        await asyncio.gather(a, library, return_exceptions=True)

    asyncio.run(scenario())
