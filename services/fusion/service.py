"""The fusion service: RGB-D frames in; per-frame stats, the model cloud and the mesh out.

| key | model | when |
|---|---|---|
| ``capture/rgbd/<camera>`` (in) | RGBDFrame | every frame |
| ``fusion/frame`` | FrameStats | one per frame received, ``ok=False`` with a reason if unusable |
| ``fusion/cloud`` | PointCloud | the model, at most every ``stream.cloud_period_s``; a query gets the latest |
| ``fusion/mesh`` (query) | Mesh | Screened Poisson of the model now; also published |
| ``fusion/reset`` (query) | PointCloud | empties the model; replies with the (empty) model |

Wiring only: the algorithms are :class:`~telepick.fusion.fusion.Fusion` and the modules it
composes. Frames are fused in a worker thread so queries are answered meanwhile; a lock keeps
the model consistent between the two.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time

import numpy as np

from telepick import keys
from telepick.bus import Bus, RawSample, Request
from telepick.codec import decode
from telepick.errors import DecodeError, InputError
from telepick.messages import FrameStats, Mesh, PointCloud, RGBDFrame

from .config import FusionSettings
from .fusion import Fusion

__all__ = ["Settings", "run"]

Settings = FusionSettings

log = logging.getLogger("telepick.fusion")


class _Node:
    """The service's state: the fusion, its lock and what was last published."""

    def __init__(self, settings: FusionSettings, bus: Bus) -> None:
        self.settings = settings
        self.bus = bus
        self.cell = settings.bus.cell
        self.fusion = Fusion(settings)
        self.lock = threading.Lock()
        self.published_version = -1
        self.published_at = 0.0

    # Frames ---------------------------------------------------------------------------------
    def fuse(self, raw: RawSample) -> FrameStats:
        """Decode and fuse one sample (worker thread); never raises."""
        try:
            frame = decode(raw.payload, RGBDFrame, encoding=raw.encoding)
        except DecodeError as error:
            return FrameStats(stamp_nanos=raw.received_nanos, sequence=0, ok=False, reason=f"undecodable frame: {error}")
        try:
            with self.lock:
                return self.fusion.register_frame(frame)
        except Exception as error:  # a bad frame must never take the service down
            log.exception("frame %d could not be fused", frame.sequence)
            return FrameStats(
                stamp_nanos=frame.stamp_nanos, sequence=frame.sequence, ok=False,
                reason=f"internal error: {type(error).__name__}: {error}",
            )

    def cloud_message(self) -> PointCloud:
        with self.lock:
            model = self.fusion.model
            return PointCloud(
                stamp_nanos=time.time_ns(),
                frame_id="world",
                points=model.points.astype(np.float32),
                colours=model.colours.copy(),
                normals=model.normals.astype(np.float32),
            )

    def maybe_publish_cloud(self) -> None:
        """Publish the model if it changed and the last one is old enough."""
        now = time.monotonic()
        version = self.fusion.model.version
        if version == self.published_version or now - self.published_at < self.settings.stream.cloud_period_s:
            return
        self.bus.publish(keys.fusion_cloud(self.cell), self.cloud_message())
        self.published_version, self.published_at = version, now

    # Queries --------------------------------------------------------------------------------
    async def on_cloud(self, request: Request) -> PointCloud:
        return await asyncio.to_thread(self.cloud_message)

    async def on_mesh(self, request: Request) -> Mesh:
        mesh = await asyncio.to_thread(self._mesh)
        self.bus.publish(keys.fusion_mesh(self.cell), mesh)
        return mesh

    async def on_reset(self, request: Request) -> PointCloud:
        def reset() -> None:
            with self.lock:
                self.fusion.reset()

        await asyncio.to_thread(reset)
        log.info("model reset on request")
        self.published_version = -1
        return await asyncio.to_thread(self.cloud_message)

    def _mesh(self) -> Mesh:
        with self.lock:  # only for the snapshot: frames go on being fused while it meshes
            if len(self.fusion.model) < 100:
                raise InputError(f"the model has {len(self.fusion.model)} points: too few for a mesh")
            cloud = self.fusion.model.cloud()
        mesh = self.fusion.mesh(cloud, apart=True)
        return Mesh(
            stamp_nanos=time.time_ns(),
            frame_id="world",
            vertices=mesh.vertices.astype(np.float32),
            triangles=mesh.triangles,
            vertex_colours=mesh.vertex_colours,
            vertex_normals=None if mesh.vertex_normals is None else mesh.vertex_normals.astype(np.float32),
        )


async def run(settings: Settings, bus: Bus) -> None:
    """Fuse frames until cancelled."""
    node = _Node(settings, bus)
    cell = settings.bus.cell
    frames = bus.subscribe_raw(keys.capture_rgbd(cell, settings.stream.camera))
    tokens = [
        bus.serve(keys.fusion_cloud(cell), node.on_cloud),
        bus.serve(keys.fusion_mesh(cell), node.on_mesh),
        bus.serve(keys.fusion_reset(cell), node.on_reset),
    ]
    log.info("fusing frames from %s", keys.capture_rgbd(cell, settings.stream.camera))
    try:
        async for raw in frames:
            stats = await asyncio.to_thread(node.fuse, raw)
            if not stats.ok:
                log.warning("frame %d rejected: %s", stats.sequence, stats.reason)
            bus.publish(keys.fusion_frame(cell), stats)
            node.maybe_publish_cloud()
    finally:
        frames.close()
        for token in tokens:
            token.undeclare()
