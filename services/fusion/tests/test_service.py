"""The service on an InMemoryBus: real frames in, stats, model cloud, mesh and reset out."""

from __future__ import annotations

import asyncio

import msgpack
import numpy as np
import pytest

from telepick import keys
from telepick.bus import InMemoryBus
from telepick.codec import encode, encoding_for
from telepick.datasets import load_frame
from telepick.errors import QueryError
from telepick.fusion.config import FusionSettings, PreprocessConfig
from telepick.fusion.service import run
from telepick.messages import FrameStats, Mesh, PointCloud, RGBDFrame


def with_depth(frame: RGBDFrame, depth: np.ndarray, sequence: int) -> RGBDFrame:
    return frame.model_copy(update={"depth": depth, "sequence": sequence})


async def next_stats(sub, timeout_s: float = 60.0) -> FrameStats:
    return await sub.next(timeout_s)


async def scenario(livingroom) -> dict[str, object]:
    bus = InMemoryBus()
    cell = bus.cell
    settings = FusionSettings(preprocess=PreprocessConfig(expected_width=640, expected_height=480))
    stats_sub = bus.subscribe(keys.fusion_frame(cell), FrameStats)
    clouds_sub = bus.subscribe(keys.fusion_cloud(cell), PointCloud)
    service = asyncio.create_task(run(settings, bus))
    await asyncio.sleep(0.05)
    frames = [load_frame(livingroom, i) for i in range(3)]
    out: dict[str, object] = {"stats": []}
    camera = keys.capture_rgbd(cell, "wrist")
    try:
        for f in frames:
            bus.publish(camera, f)
            out["stats"].append(await next_stats(stats_sub))
        # Bad frames: all-invalid depth, a wrong size, a payload that does not decode.
        bus.publish(camera, with_depth(frames[0], np.zeros_like(frames[0].depth), 10))
        out["stats"].append(await next_stats(stats_sub))
        small = frames[0].model_copy(
            update={
                "sequence": 11,
                "colour": np.ascontiguousarray(frames[0].colour[:240, :320]),
                "depth": np.ascontiguousarray(frames[0].depth[:240, :320]),
                "intrinsics": frames[0].intrinsics.model_copy(update={"width": 320, "height": 240}),
            }
        )
        bus.publish(camera, small)
        out["stats"].append(await next_stats(stats_sub))
        broken = msgpack.unpackb(encode(frames[0]), raw=False)
        broken["depth"]["shape"] = [10, 10]
        bus.publish_raw(camera, msgpack.packb(broken, use_bin_type=True), encoding=encoding_for(RGBDFrame))
        out["stats"].append(await next_stats(stats_sub))
        # The service is still alive and fuses the next good frame.
        bus.publish(camera, frames[2].model_copy(update={"sequence": 12}))
        out["stats"].append(await next_stats(stats_sub))
        out["published_cloud"] = await clouds_sub.next(5.0)
        out["cloud"] = [c async for c in bus.query(keys.fusion_cloud(cell), PointCloud, timeout_s=30)]
        # While the mesh is built (in a child process) frames go on being fused.
        answered: list[str] = []

        async def mesh() -> list[Mesh]:
            replies = [m async for m in bus.query(keys.fusion_mesh(cell), Mesh, timeout_s=60)]
            answered.append("mesh")
            return replies

        mesh_request = asyncio.create_task(mesh())
        await asyncio.sleep(0.2)
        bus.publish(camera, frames[1].model_copy(update={"sequence": 13}))
        out["fused_meanwhile"] = await next_stats(stats_sub)
        answered.append("frame")
        out["mesh"] = await mesh_request
        out["answered"] = answered
        out["reset"] = [c async for c in bus.query(keys.fusion_reset(cell), PointCloud, timeout_s=30)]
        try:
            out["mesh_after_reset"] = [m async for m in bus.query(keys.fusion_mesh(cell), Mesh, timeout_s=30)]
        except QueryError as error:
            out["mesh_after_reset"] = error
        assert not service.done()
    finally:
        service.cancel()
        with pytest.raises(asyncio.CancelledError):
            await service
        await bus.close()
    return out


def test_service_fuses_frames_and_reports_bad_ones(livingroom) -> None:
    out = asyncio.run(scenario(livingroom))
    stats: list[FrameStats] = out["stats"]  # type: ignore[assignment]
    good = stats[:3]
    assert all(s.ok for s in good), [s.reason for s in good]
    assert good[0].path.endswith("first") and good[1].model_points > good[0].model_points
    # The living room moves about 2 cm per frame: poses relative to the first frame match GT.
    gt = livingroom.groundtruth
    truth = np.linalg.inv(gt[livingroom.frames[0].timestamp]) @ gt[livingroom.frames[2].timestamp]
    estimate = np.linalg.inv(good[0].world_from_camera) @ good[2].world_from_camera
    assert np.linalg.norm(estimate[:3, 3] - truth[:3, 3]) < 2e-3
    zero, wrong_size, undecodable, after = stats[3:]
    assert not zero.ok and "no valid depth" in zero.reason
    assert not wrong_size.ok and "wrong size" in wrong_size.reason
    assert not undecodable.ok and "undecodable" in undecodable.reason
    assert after.ok and after.sequence == 12
    published: PointCloud = out["published_cloud"]  # type: ignore[assignment]
    assert len(published.points) == good[0].model_points
    (cloud,) = out["cloud"]  # type: ignore[misc]
    assert len(cloud.points) == after.model_points and cloud.normals is not None
    assert out["answered"] == ["frame", "mesh"] and out["fused_meanwhile"].ok  # not held up by the mesh
    (mesh,) = out["mesh"]  # type: ignore[misc]
    assert len(mesh.triangles) > 1000
    lo, hi = cloud.points.min(axis=0), cloud.points.max(axis=0)
    inside = np.all((mesh.vertices >= lo - 0.2) & (mesh.vertices <= hi + 0.2), axis=1)
    assert inside.mean() > 0.95
    (empty,) = out["reset"]  # type: ignore[misc]
    assert len(empty.points) == 0
    assert isinstance(out["mesh_after_reset"], QueryError)
