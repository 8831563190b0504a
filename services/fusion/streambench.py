"""``telepick bench fusion``: the streaming service's sustained frame rate on a recorded sequence.

The frames of a TUM-layout folder are loaded and encoded first (as a camera would publish them,
prior included unless ``use_prior`` is off), then published on an InMemoryBus to the fusion
service as fast as it takes them: ``window`` frames are kept in flight (below the RGB-D receive
queue's depth, so none is dropped), so the service never waits for the publisher. Frames per
second = frames / wall time from the first publish to the last FrameStats; that is decode,
registration and merge, everything the service does per frame. Peak RSS is the process's,
reported before the stream (the preloaded frames) and after it (the model's growth on top).
"""

from __future__ import annotations

import asyncio
import resource
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config import FusionSettings
from .metrics import rpe_from_trajectories

__all__ = ["StreamResult", "bench_stream"]


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


@dataclass
class StreamResult:
    dataset: str
    frames: int
    frames_ok: int
    wall_s: float
    frames_per_s: float
    mean_frame_ms: float  # time inside the fusion per frame (FrameStats.duration_ms)
    p90_frame_ms: float
    model_points: int
    rss_before_mb: float
    rss_peak_mb: float
    rpe: dict[str, Any] | None
    paths: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return dict(vars(self))


async def _stream(payloads: list[tuple[bytes, str]], settings: FusionSettings, window: int) -> tuple[list, float]:
    from telepick import keys
    from telepick.bus import InMemoryBus
    from telepick.messages import FrameStats

    from .service import run

    bus = InMemoryBus()
    cell = bus.cell
    stats_sub = bus.subscribe(keys.fusion_frame(cell), FrameStats)
    service = asyncio.create_task(run(settings, bus))
    await asyncio.sleep(0.05)
    key = keys.capture_rgbd(cell, "bench")
    stats: list[FrameStats] = []
    sent = 0
    start = time.perf_counter()
    try:
        while len(stats) < len(payloads):
            while sent < len(payloads) and sent - len(stats) < window:
                payload, encoding = payloads[sent]
                bus.publish_raw(key, payload, encoding=encoding)
                sent += 1
            stats.append(await stats_sub.next(300.0))
        wall = time.perf_counter() - start
    finally:
        service.cancel()
        try:
            await service
        except asyncio.CancelledError:
            pass
        await bus.close()
    return stats, wall


def bench_stream(
    path: Path,
    settings: FusionSettings | None = None,
    *,
    max_frames: int | None = None,
    stride: int = 1,
    window: int = 2,
    use_prior: bool = True,
) -> StreamResult:
    """Stream one TUM-layout folder through the fusion service and time it."""
    from telepick.codec import encode, encoding_for
    from telepick.datasets import load_frame, lookup_pose, read_dataset

    if not 1 <= window <= 3:
        raise ValueError("window must be 1..3 (the RGB-D receive queue keeps 4)")
    settings = settings or FusionSettings()
    dataset = read_dataset(path)
    indices = list(range(0, len(dataset), max(1, stride)))[: max_frames or None]
    payloads = []
    for sequence, index in enumerate(indices):
        frame = load_frame(dataset, index).model_copy(update={"sequence": sequence})
        if not use_prior:
            frame = frame.model_copy(update={"world_from_camera": None})
        payloads.append((encode(frame), encoding_for(frame)))
    rss_before = _rss_mb()
    stats, wall = asyncio.run(_stream(payloads, settings, window))
    ok = [s for s in stats if s.ok]
    paths: dict[str, int] = {}
    for s in ok:
        paths[s.path] = paths.get(s.path, 0) + 1
    rpe = None
    if dataset.groundtruth:
        pairs = [
            (lookup_pose(dataset.groundtruth, dataset.frames[indices[s.sequence]].timestamp), s.world_from_camera)
            for s in ok
        ]
        pairs = [(g, np.asarray(p)) for g, p in pairs if g is not None and p is not None]
        if len(pairs) >= 2:
            rpe = rpe_from_trajectories(np.array([g for g, _ in pairs]), np.array([p for _, p in pairs])).as_dict()
    durations = np.array([s.duration_ms for s in stats]) if stats else np.zeros(1)
    return StreamResult(
        dataset=str(path),
        frames=len(stats),
        frames_ok=len(ok),
        wall_s=wall,
        frames_per_s=len(stats) / wall if wall > 0 else 0.0,
        mean_frame_ms=float(durations.mean()),
        p90_frame_ms=float(np.percentile(durations, 90)),
        model_points=stats[-1].model_points if stats else 0,
        rss_before_mb=rss_before,
        rss_peak_mb=_rss_mb(),
        rpe=rpe,
        paths=paths,
    )
