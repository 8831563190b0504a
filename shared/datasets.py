"""TUM-layout RGB-D folders: the format every offline command reads and the twin exports.

A folder holds ``rgb.txt`` and ``depth.txt`` (``timestamp path`` lines, ``#`` comments),
``intrinsics.json`` (``width, height, fx, fy, cx, cy, depth_scale``; depth in metres = png value /
depth_scale) and optionally ``groundtruth.txt`` and ``prior.txt`` (TUM trajectories
``timestamp tx ty tz qx qy qz qw`` of ``world_from_camera``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .messages import CameraIntrinsics, RGBDFrame
from .transforms import pose_from_tum, tum_from_pose

__all__ = [
    "FrameRef",
    "TumDataset",
    "load_frame",
    "lookup_pose",
    "read_dataset",
    "read_trajectory",
    "write_dataset_index",
    "write_trajectory",
]

# Colour and depth (and poses) closer in time than this belong to one frame (TUM's tool uses 20 ms).
MAX_TIME_DIFFERENCE_S = 0.02


@dataclass(frozen=True, slots=True)
class FrameRef:
    timestamp: float
    rgb_path: Path
    depth_path: Path


@dataclass(frozen=True)
class TumDataset:
    root: Path
    intrinsics: CameraIntrinsics
    depth_scale: float
    frames: list[FrameRef]
    groundtruth: dict[float, np.ndarray] | None
    prior: dict[float, np.ndarray] | None

    def __len__(self) -> int:
        return len(self.frames)


def _read_list(path: Path) -> list[tuple[float, str]]:
    entries = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            entries.append((float(parts[0]), parts[1]))
        except (ValueError, IndexError) as error:
            raise InputError(f"{path}:{number}: expected 'timestamp path', got {line!r}") from error
    return entries


def read_trajectory(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (N,) and poses (N, 4, 4) of a TUM trajectory file."""
    path = Path(path)
    stamps, poses = [], []
    try:
        lines = path.read_text().splitlines()
    except OSError as error:
        raise InputError(f"cannot read trajectory {path}: {error.strerror}") from error
    for number, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            values = np.array([float(v) for v in line.split()])
            if values.shape != (8,):
                raise ValueError(f"{values.size} values")
            poses.append(pose_from_tum(values[1:]))
        except ValueError as error:
            raise InputError(f"{path}:{number}: expected 'timestamp tx ty tz qx qy qz qw': {error}") from error
        stamps.append(values[0])
    return np.asarray(stamps, dtype=np.float64), np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)


def write_trajectory(path: Path | str, timestamps: Sequence[float], poses: Sequence[np.ndarray] | np.ndarray, *, comment: str = "") -> None:
    """Write ``world_from_camera`` poses as a TUM trajectory."""
    lines = [f"# {comment}" if comment else "# timestamp tx ty tz qx qy qz qw"]
    for stamp, pose in zip(timestamps, poses, strict=True):
        lines.append(f"{stamp:.6f} " + " ".join(f"{v:.7f}" for v in tum_from_pose(pose)))
    Path(path).write_text("\n".join(lines) + "\n")


def lookup_pose(trajectory: dict[float, np.ndarray] | None, timestamp: float) -> np.ndarray | None:
    """The pose nearest ``timestamp`` within 20 ms, or None."""
    if not trajectory:
        return None
    nearest = min(trajectory, key=lambda t: abs(t - timestamp))
    return trajectory[nearest] if abs(nearest - timestamp) <= MAX_TIME_DIFFERENCE_S else None


def read_dataset(path: Path | str) -> TumDataset:
    """Index a TUM-layout folder (images are read lazily by :func:`load_frame`)."""
    root = Path(path)
    for name in ("rgb.txt", "depth.txt", "intrinsics.json"):
        if not (root / name).is_file():
            raise InputError(f"{root} is not a TUM-layout data set: {name} is missing")
    try:
        raw = json.loads((root / "intrinsics.json").read_text())
        intrinsics = CameraIntrinsics(**{k: raw[k] for k in ("width", "height", "fx", "fy", "cx", "cy")})
        depth_scale = float(raw["depth_scale"])
    except (KeyError, ValueError, TypeError) as error:
        raise InputError(f"{root / 'intrinsics.json'}: {error}") from error
    depth = _read_list(root / "depth.txt")
    if not depth:
        raise InputError(f"{root / 'depth.txt'} lists no frames")
    depth_stamps = np.array([t for t, _ in depth])
    frames = []
    for stamp, rgb in _read_list(root / "rgb.txt"):
        i = int(np.argmin(np.abs(depth_stamps - stamp)))
        if abs(depth_stamps[i] - stamp) <= MAX_TIME_DIFFERENCE_S:
            frames.append(FrameRef(stamp, root / rgb, root / depth[i][1]))
    if not frames:
        raise InputError(f"{root}: no colour frame has a depth frame within {MAX_TIME_DIFFERENCE_S} s")

    def trajectory(name: str) -> dict[float, np.ndarray] | None:
        if not (root / name).is_file():
            return None
        stamps, poses = read_trajectory(root / name)
        return dict(zip(stamps.tolist(), poses, strict=True))

    return TumDataset(root, intrinsics, depth_scale, frames, trajectory("groundtruth.txt"), trajectory("prior.txt"))


def _read_image(path: Path) -> np.ndarray:
    try:
        import open3d as o3d
    except ImportError as error:  # pragma: no cover - depends on the install
        raise InputError("reading images needs open3d: pip install 'telepick[capture]'") from error
    if not path.is_file():
        raise InputError(f"image {path} does not exist")
    image = np.asarray(o3d.io.read_image(str(path)))
    if image.size == 0:
        raise InputError(f"cannot decode image {path}")
    return image


def load_frame(dataset: TumDataset, index: int, *, camera: str = "camera") -> RGBDFrame:
    """Frame ``index`` as an RGBDFrame, with the data set's prior (if any) as ``world_from_camera``."""
    ref = dataset.frames[index]
    colour = _read_image(ref.rgb_path)
    if colour.ndim == 2:
        colour = np.repeat(colour[:, :, None], 3, axis=2)
    colour = np.ascontiguousarray(colour[:, :, :3]).astype(np.uint8, copy=False)
    depth = _read_image(ref.depth_path)
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise InputError(f"depth image {ref.depth_path} must be 16-bit single-channel, got {depth.dtype} {depth.shape}")
    prior = lookup_pose(dataset.prior, ref.timestamp)
    return RGBDFrame(
        stamp_nanos=int(round(ref.timestamp * 1e9)),
        frame_id=camera,
        sequence=index,
        colour=colour,
        depth=depth,
        depth_scale=dataset.depth_scale,
        intrinsics=dataset.intrinsics,
        world_from_camera=prior,
    )


def write_dataset_index(
    root: Path | str,
    timestamps: Sequence[float],
    rgb_paths: Sequence[str],
    depth_paths: Sequence[str],
    intrinsics: CameraIntrinsics,
    depth_scale: float,
) -> None:
    """Write ``rgb.txt``, ``depth.txt`` and ``intrinsics.json`` for images already in ``root``."""
    root = Path(root)
    header = "# timestamp filename\n"
    (root / "rgb.txt").write_text(header + "".join(f"{t:.6f} {p}\n" for t, p in zip(timestamps, rgb_paths, strict=True)))
    (root / "depth.txt").write_text(header + "".join(f"{t:.6f} {p}\n" for t, p in zip(timestamps, depth_paths, strict=True)))
    (root / "intrinsics.json").write_text(
        json.dumps({**intrinsics.model_dump(), "depth_scale": depth_scale}, indent=1) + "\n"
    )
