"""Trajectory error metrics: RPE over consecutive frames as the TUM RGB-D benchmark defines it."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from telepick.transforms import rotation_angle_deg

__all__ = ["RelativePoseError", "relative_errors", "rpe_from_relative", "rpe_from_trajectories"]


@dataclass(frozen=True, slots=True)
class RelativePoseError:
    """RMSE and standard deviation of the per-pair translation (m) and rotation (deg) errors."""

    pairs: int
    translation_rmse_m: float
    translation_std_m: float
    rotation_rmse_deg: float
    rotation_std_deg: float

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


def relative_errors(
    truth: Sequence[np.ndarray], estimate: Sequence[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair errors of relative motions: ``E_i = inv(Q_i) P_i`` (translation m, rotation deg)."""
    translation, rotation = [], []
    for q, p in zip(truth, estimate, strict=True):
        error = np.linalg.inv(q) @ p
        translation.append(float(np.linalg.norm(error[:3, 3])))
        rotation.append(rotation_angle_deg(error))
    return np.asarray(translation), np.asarray(rotation)


def _summary(translation: np.ndarray, rotation: np.ndarray) -> RelativePoseError:
    if len(translation) == 0:
        nan = float("nan")
        return RelativePoseError(0, nan, nan, nan, nan)
    return RelativePoseError(
        len(translation),
        float(np.sqrt(np.mean(translation**2))),
        float(np.std(translation)),
        float(np.sqrt(np.mean(rotation**2))),
        float(np.std(rotation)),
    )


def rpe_from_relative(truth: Sequence[np.ndarray], estimate: Sequence[np.ndarray]) -> RelativePoseError:
    """RPE of estimated relative motions ``camera_i_from_camera_j`` against the true ones."""
    return _summary(*relative_errors(truth, estimate))


def rpe_from_trajectories(truth: np.ndarray, estimate: np.ndarray) -> RelativePoseError:
    """RPE over consecutive frames of two ``world_from_camera`` trajectories (N, 4, 4).

    TUM's definition with delta = 1 frame: ``E_i = inv(inv(Q_i) Q_{i+1}) inv(P_i) P_{i+1}``.
    """
    rel = lambda poses: [np.linalg.inv(a) @ b for a, b in zip(poses[:-1], poses[1:], strict=True)]  # noqa: E731
    return rpe_from_relative(rel(truth), rel(estimate))
