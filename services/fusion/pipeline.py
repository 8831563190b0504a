"""Offline fusion of a TUM-layout folder: data set -> Fusion -> trajectory, cloud, mesh, figures.

``telepick fuse`` runs this; the service runs the same :class:`~telepick.fusion.fusion.Fusion`
on frames from the bus.
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from telepick.messages import FrameStats

from .config import FusionSettings
from .fusion import Fusion
from .metrics import RelativePoseError, rpe_from_trajectories

__all__ = ["FuseResult", "FusePipeline", "write_cloud", "write_mesh"]


@dataclass
class FuseResult:
    dataset: str
    method: str
    target: str  # what each frame was registered to: "model" or "frame"
    used_prior: bool
    timestamps: list[float] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    stats: list[FrameStats] = field(default_factory=list)
    wall_s: float = 0.0
    registration_s: float = 0.0
    peak_rss_mb: float = 0.0
    rpe: RelativePoseError | None = None

    def summary(self) -> dict[str, Any]:
        ok = [s for s in self.stats if s.ok]
        paths: dict[str, int] = {}
        for s in ok:
            paths[s.path] = paths.get(s.path, 0) + 1
        return {
            "dataset": self.dataset,
            "method": self.method,
            "registered_to": self.target,
            "used_prior": self.used_prior,
            "frames": len(self.stats),
            "frames_ok": len(ok),
            "rejected": {s.sequence: s.reason for s in self.stats if not s.ok},
            "model_points": self.stats[-1].model_points if self.stats else 0,
            "wall_s": self.wall_s,
            "frames_per_s": len(self.stats) / self.wall_s if self.wall_s else 0.0,
            "mean_frame_ms": float(np.mean([s.duration_ms for s in self.stats])) if self.stats else 0.0,
            "peak_rss_mb": self.peak_rss_mb,
            "paths": paths,
            "rpe": self.rpe.as_dict() if self.rpe else None,
        }


class FusePipeline:
    """Fuse the frames of one data set in order (every ``stride``-th, at most ``max_frames``)."""

    def __init__(
        self,
        dataset_path: Path,
        settings: FusionSettings,
        *,
        method: str = "telepick",
        use_prior: bool = True,
        max_frames: int | None = None,
        stride: int = 1,
    ) -> None:
        from telepick.datasets import read_dataset

        self.dataset = read_dataset(dataset_path)
        self.settings = settings
        self.fusion = Fusion(settings, method=method, use_prior=use_prior)
        self.use_prior = use_prior and self.dataset.prior is not None
        self.indices = list(range(0, len(self.dataset), max(1, stride)))[: max_frames or None]

    # Public interface -----------------------------------------------------------------------
    def run(self, progress: Callable[..., Iterable[int]] = lambda it, **_: it) -> FuseResult:
        from telepick.datasets import load_frame

        result = FuseResult(
            str(self.dataset.root), self.fusion.method, self.settings.model.target, self.use_prior
        )
        start = time.perf_counter()
        for index in progress(self.indices, total=len(self.indices), desc="fuse", unit="frame"):
            stats = self.fusion.register_frame(load_frame(self.dataset, index))
            result.stats.append(stats)
            if stats.ok and stats.world_from_camera is not None:
                result.timestamps.append(self.dataset.frames[index].timestamp)
                result.poses.append(np.asarray(stats.world_from_camera))
        result.wall_s = time.perf_counter() - start
        result.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        result.rpe = self._rpe(result)
        return result

    # Private interface ----------------------------------------------------------------------
    def _rpe(self, result: FuseResult) -> RelativePoseError | None:
        """RPE over consecutive fused frames that have ground truth (None without any)."""
        from telepick.datasets import lookup_pose

        if not self.dataset.groundtruth or len(result.poses) < 2:
            return None
        pairs = [
            (lookup_pose(self.dataset.groundtruth, t), p) for t, p in zip(result.timestamps, result.poses, strict=True)
        ]
        pairs = [(g, p) for g, p in pairs if g is not None]
        if len(pairs) < 2:
            return None
        return rpe_from_trajectories(np.array([g for g, _ in pairs]), np.array([p for _, p in pairs]))


def write_cloud(path: Path, fusion: Fusion) -> None:
    """The model as a PLY point cloud (colours and normals included)."""
    import open3d as o3d

    from .baselines import to_open3d

    if not o3d.io.write_point_cloud(str(path), to_open3d(fusion.model.cloud())):
        raise OSError(f"cannot write {path}")


def write_mesh(path: Path, fusion: Fusion) -> None:
    """The model's Screened Poisson mesh as a PLY file."""
    import open3d as o3d

    if not o3d.io.write_triangle_mesh(str(path), fusion.mesh().to_open3d()):
        raise OSError(f"cannot write {path}")
