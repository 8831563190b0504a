"""The service on a replayed MCAP recording of a twin scan: the model lies on the twin's meshes.

A short, low-resolution twin scan is exported (``telepick twin export``'s code), its frames are
written to an MCAP file as the recorder would store them, and the file is replayed through
``telepick.mcapfile`` into the fusion service on an InMemoryBus, byte for byte. The model the
service answers with is then measured against the meshes of ``world.json``.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest

from telepick import keys
from telepick.bus import InMemoryBus
from telepick.codec import encode, encoding_for
from telepick.datasets import load_frame, read_dataset
from telepick.fusion.config import FusionSettings
from telepick.fusion.service import run
from telepick.mcapfile import RecordingWriter
from telepick.messages import FrameStats, PointCloud
from telepick.replay import select_messages

FRAMES = 10
CELL = "c1"


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> tuple[Path, Path]:
    """(twin export folder, MCAP file of its frames on capture/rgbd/wrist)."""
    from telepick.capture.config import SimCameraSettings
    from telepick.capture.export import export_twin

    directory = tmp_path_factory.mktemp("twin")
    # A quarter of the resolution with a quarter of the disparity noise: the same metric noise.
    camera = SimCameraSettings().scaled(160, 120)
    camera = camera.model_copy(update={"noise": camera.noise.model_copy(update={"disparity_sigma_px": 0.0375})})
    export_twin(directory, seed=5, frames=FRAMES, objects=3, camera=camera)
    dataset = read_dataset(directory)
    path = directory / "scan.mcap"
    writer = RecordingWriter(path)
    key = keys.capture_rgbd(CELL, "wrist")
    for index in range(len(dataset)):
        frame = load_frame(dataset, index).model_copy(update={"sequence": index})
        writer.write(key, encode(frame), encoding_for(frame), log_time_ns=frame.stamp_nanos)
    writer.finish()
    return directory, path


async def replay_into_service(path: Path) -> tuple[list[FrameStats], PointCloud]:
    """Replay the recording into the service, one frame at a time (each once its stats arrived,
    as a real-time replay at the service's pace would), then ask for the model."""
    bus = InMemoryBus(cell=CELL)
    stats_sub = bus.subscribe(keys.fusion_frame(CELL), FrameStats)
    service = asyncio.create_task(run(FusionSettings(), bus))
    await asyncio.sleep(0.05)
    stats: list[FrameStats] = []
    try:
        for message in select_messages(path, key_exprs=[keys.capture_rgbd(CELL, "*")]):
            bus.publish_raw(message.key, message.payload, encoding=message.encoding)
            stats.append(await stats_sub.next(60.0))
        (cloud,) = [c async for c in bus.query(keys.fusion_cloud(CELL), PointCloud, timeout_s=30)]
    finally:
        service.cancel()
        with pytest.raises(asyncio.CancelledError):
            await service
        await bus.close()
    return stats, cloud


def mesh_scene(directory: Path):
    """Open3D raycasting scene of every mesh of world.json placed in the world; and the objects."""
    import open3d as o3d

    world = json.loads((directory / "world.json").read_text())
    scene = o3d.t.geometry.RaycastingScene()
    objects = {}
    for entry in world["objects"] + world["static"]:
        mesh = o3d.io.read_triangle_mesh(str(directory / entry["mesh"]))
        mesh.transform(np.array(entry["world_from_object"]))
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        if entry in world["objects"]:
            objects[entry["name"]] = mesh
    return scene, objects


def distance_to(scene, points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    return scene.compute_distance(o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))).numpy()


def test_replayed_twin_scan_fuses_onto_the_meshes(recording) -> None:
    import open3d as o3d

    directory, path = recording
    stats, cloud = asyncio.run(replay_into_service(path))
    assert len(stats) == FRAMES and all(s.ok for s in stats), [s.reason for s in stats if not s.ok]
    assert [s.sequence for s in stats] == list(range(FRAMES))  # every frame replayed, in order
    # Poses: within the prior's trust region of the truth (the prior: 2 mm, 0.2 deg); the tight
    # check of poses and model at the twin's 2 mm spacing is the next test. Here: the service,
    # fed by a replay, at its default 1 cm spacing.
    dataset = read_dataset(directory)
    for index, s in enumerate(stats):
        truth = dataset.groundtruth[dataset.frames[index].timestamp]
        error = np.linalg.inv(truth) @ np.asarray(s.world_from_camera)
        assert np.linalg.norm(error[:3, 3]) < 0.03, (index, s.path, error[:3, 3])
    # The model: on the meshes (accuracy) ...
    assert len(cloud.points) == stats[-1].model_points > 1000
    distance = distance_to(mesh_scene(directory)[0], cloud.points)
    # Tolerance: the model spacing (1 cm).
    assert np.median(distance) < 0.01, np.median(distance)
    assert np.mean(distance < 0.015) > 0.8, np.mean(distance < 0.015)
    # ... and every object seen and rebuilt: model points on each object's mesh.
    _, objects = mesh_scene(directory)
    for name, mesh in objects.items():
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        on_object = distance_to(scene, cloud.points) < 0.005
        assert on_object.sum() > 10, (name, int(on_object.sum()))


def test_prior_tracking_stays_on_the_prior_on_a_twin_scan(recording) -> None:
    """Fused with the robot's prior (2 mm, 0.2 deg hand-eye error) at the twin's 2 mm model spacing,
    the poses stay within the prior's error of the truth and the model on the meshes: the
    registration's points, counted one independent residual each, used to drag the poses of this
    texture-less table scene 1-2 cm off along the table (issue #4; with ``prior_data_points=None``
    this test sees 12 mm)."""
    from telepick.fusion.config import ModelConfig
    from telepick.fusion.fusion import Fusion

    directory, _ = recording
    fusion = Fusion(FusionSettings(model=ModelConfig(dedup_radius_m=0.002)))  # the twin's spacing
    dataset = read_dataset(directory)
    errors = []
    for index in range(len(dataset)):
        s = fusion.register_frame(load_frame(dataset, index).model_copy(update={"sequence": index}))
        assert s.ok, s.reason
        truth = dataset.groundtruth[dataset.frames[index].timestamp]
        error = np.linalg.inv(truth) @ np.asarray(s.world_from_camera)
        angle = np.degrees(np.arccos(np.clip((np.trace(error[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
        errors.append((float(np.linalg.norm(error[:3, 3])), float(angle)))
    translation, rotation = np.array(errors).T
    assert translation.max() < 0.004, translation  # the prior alone: 2 mm
    assert rotation.max() < 0.4, rotation  # the prior alone: 0.2 deg
    distance = distance_to(mesh_scene(directory)[0], fusion.model.points)
    assert np.median(distance) < 0.003, np.median(distance)
