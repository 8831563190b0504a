"""Rigid transforms as 4x4 numpy matrices, named ``<to>_from_<from>``."""

from __future__ import annotations

import numpy as np

__all__ = ["matrix_from_quaternion", "pose_from_tum", "quaternion_from_matrix", "rotation_angle_deg", "tum_from_pose"]


def matrix_from_quaternion(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """3x3 rotation of a unit quaternion (normalised first)."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError("quaternion has zero or non-finite length")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """(qx, qy, qz, qw) of a 3x3 rotation, with qw >= 0."""
    m = np.asarray(rotation, dtype=np.float64)[:3, :3]
    trace = np.trace(m)
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = np.empty(4)
        q[i] = 0.25 * s
        q[j] = (m[j, i] + m[i, j]) / s
        q[k] = (m[k, i] + m[i, k]) / s
        q[3] = (m[k, j] - m[j, k]) / s
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def pose_from_tum(values: np.ndarray) -> np.ndarray:
    """4x4 pose from TUM ``tx ty tz qx qy qz qw``."""
    tx, ty, tz, qx, qy, qz, qw = (float(v) for v in values)
    pose = np.eye(4)
    pose[:3, :3] = matrix_from_quaternion(qx, qy, qz, qw)
    pose[:3, 3] = (tx, ty, tz)
    return pose


def tum_from_pose(pose: np.ndarray) -> np.ndarray:
    """TUM ``tx ty tz qx qy qz qw`` of a 4x4 pose."""
    pose = np.asarray(pose, dtype=np.float64)
    return np.concatenate([pose[:3, 3], quaternion_from_matrix(pose[:3, :3])])


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """Angle of a rotation (3x3 or the rotation block of a 4x4), in degrees."""
    r = np.asarray(rotation)[:3, :3]
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))
