"""Unit normals from the k nearest neighbours' covariance, oriented towards the viewpoint.

Everything is batched over points with closed forms for the 3x3 algebra (six covariance sums,
the trigonometric eigenvalue formula, a cross product for the eigenvector): for tens of thousands
of tiny matrices this is several times faster than ``einsum`` + ``numpy.linalg.eigh``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .preprocess import query_workers

__all__ = ["adaptive_normals", "estimate_normals", "normals_and_variation", "neighbours", "smallest_eigenvectors", "solve_symmetric_3x3"]


def neighbours(
    tree: cKDTree, points: np.ndarray, *, k: int, radius_m: float, self_index: np.ndarray | None = None,
    workers: int = -1,
) -> np.ndarray:
    """Indices (N, k) of each point's k nearest neighbours within ``radius_m``.

    Missing neighbours (fewer than k inside the radius) are replaced by the point itself, so
    they add nothing to a covariance or a gradient fit. The point itself is row ``i`` of the
    tree's cloud unless ``self_index`` says which rows ``points`` are (a subset of the cloud).
    ``workers``: the most threads the query may take (-1: every core; see ``query_workers``).
    """
    k = min(k, tree.n)
    _, index = tree.query(points, k=k, distance_upper_bound=radius_m, workers=query_workers(len(points), workers))
    index = index.reshape(len(points), k)
    missing = index >= tree.n
    if missing.any():
        own = np.arange(len(points)) if self_index is None else np.asarray(self_index)
        index = np.where(missing, own[:, None], index)
    return index


def _sym(s: tuple[np.ndarray, ...]) -> np.ndarray:
    """(N, 3, 3) from the six unique entries (xx, yy, zz, xy, xz, yz)."""
    xx, yy, zz, xy, xz, yz = s
    return np.stack([np.stack([xx, xy, xz], -1), np.stack([xy, yy, yz], -1), np.stack([xz, yz, zz], -1)], -2)


def smallest_eigenvectors(
    m: np.ndarray, *, with_values: bool = False
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Unit eigenvector of the smallest eigenvalue of each symmetric (N, 3, 3) matrix.

    Eigenvalue by the trigonometric formula (Smith 1961); eigenvector as the longest cross
    product of two rows of ``M - lambda I``. Isotropic matrices give an arbitrary unit vector.
    ``with_values`` also returns the smallest eigenvalues, (vectors, values).
    """
    a00, a11, a22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    a01, a02, a12 = m[:, 0, 1], m[:, 0, 2], m[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    safe = np.where(p > 0, p, 1.0)
    b00, b11, b22 = (a00 - q) / safe, (a11 - q) / safe, (a22 - q) / safe
    b01, b02, b12 = a01 / safe, a02 / safe, a12 / safe
    det = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    phi = np.arccos(np.clip(det / 2.0, -1.0, 1.0)) / 3.0
    smallest = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    shifted = m - smallest[:, None, None] * np.eye(3)
    r0, r1, r2 = shifted[:, 0], shifted[:, 1], shifted[:, 2]
    candidates = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)], 1)
    length = np.linalg.norm(candidates, axis=2)
    best = np.argmax(length, axis=1)
    rows = np.arange(len(m))
    vector = candidates[rows, best]
    norm = length[rows, best]
    out = np.zeros_like(vector)
    ok = norm > 0
    out[ok] = vector[ok] / norm[ok, None]
    out[~ok] = (0.0, 0.0, 1.0)
    if with_values:
        return out, smallest
    return out


def solve_symmetric_3x3(entries: tuple[np.ndarray, ...], rhs: np.ndarray) -> np.ndarray:
    """Solve ``A x = b`` per row for symmetric A given by its six entries, by the adjugate.

    Singular systems give 0.
    """
    xx, yy, zz, xy, xz, yz = entries
    c00 = yy * zz - yz * yz
    c01 = xz * yz - xy * zz
    c02 = xy * yz - xz * yy
    c11 = xx * zz - xz * xz
    c12 = xy * xz - xx * yz
    c22 = xx * yy - xy * xy
    det = xx * c00 + xy * c01 + xz * c02
    inv = np.where(np.abs(det) > 1e-300, 1.0 / np.where(det == 0, 1.0, det), 0.0)
    b0, b1, b2 = rhs[:, 0], rhs[:, 1], rhs[:, 2]
    return np.stack(
        [(c00 * b0 + c01 * b1 + c02 * b2) * inv, (c01 * b0 + c11 * b1 + c12 * b2) * inv, (c02 * b0 + c12 * b1 + c22 * b2) * inv],
        axis=1,
    )


def estimate_normals(
    points: np.ndarray,
    index: np.ndarray,
    *,
    viewpoint: np.ndarray | None = None,
    centres: np.ndarray | None = None,
) -> np.ndarray:
    """The smallest-eigenvalue eigenvector of each neighbourhood's covariance (N, 3).

    ``index`` comes from :func:`neighbours`: row ``i`` lists the neighbours (rows of ``points``)
    of the ``i``-th point asked about, which is ``points[i]`` unless ``centres`` gives the asked
    points (a subset of the cloud). Normals point towards ``viewpoint`` when given.
    """
    normals = smallest_eigenvectors(_sym(_covariance_sums(points, index)))
    if viewpoint is not None:
        _orient(normals, viewpoint - (points if centres is None else centres))
    return normals


def _covariance_sums(points: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, ...]:
    """(xx, yy, zz, xy, xz, yz) sums of each neighbourhood ``index`` about its own mean."""
    x, y, z = (points[:, axis][index] for axis in range(3))  # (N, k) each
    x = x - x.mean(axis=1, keepdims=True)
    y = y - y.mean(axis=1, keepdims=True)
    z = z - z.mean(axis=1, keepdims=True)
    return tuple(np.einsum("ij,ij->i", a, b) for a, b in ((x, x), (y, y), (z, z), (x, y), (x, z), (y, z)))


def _orient(normals: np.ndarray, towards: np.ndarray) -> None:
    """Flip, in place, the normals that point away from ``towards`` (per-point directions)."""
    normals[np.einsum("ij,ij->i", normals, towards) < 0] *= -1.0


def normals_and_variation(points: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unoriented normals (N, 3) of the neighbourhoods ``index`` and their surface variation
    (smallest covariance eigenvalue over the trace: 0 on a plane, 1/3 at most)."""
    sums = _covariance_sums(points, index)
    normals, smallest = smallest_eigenvectors(_sym(sums), with_values=True)
    return normals, smallest / np.maximum(sums[0] + sums[1] + sums[2], 1e-300)


def adaptive_normals(
    narrow: tuple[np.ndarray, np.ndarray],
    wide: tuple[np.ndarray, np.ndarray],
    points: np.ndarray,
    *,
    viewpoint: np.ndarray | None = None,
) -> np.ndarray:
    """Per point the wide fit's normal where it is planar, the narrow fit's elsewhere (N, 3).

    ``narrow`` and ``wide`` are (normals, surface variation) of each point's narrow and wide
    neighbourhood (:func:`normals_and_variation`). A wide fit averages the depth noise of many
    points, which a narrow one cannot, but across an edge (a part on a table) it tilts the normal
    of the surface towards the other one and biases a point-to-plane rotation. The wide normal is
    kept where its surface variation is no larger than the narrow one's, i.e. where widening the
    support found no second surface. Normals point towards ``viewpoint`` when given.
    """
    normals = np.where((wide[1] <= narrow[1])[:, None], wide[0], narrow[0])
    if viewpoint is not None:
        _orient(normals, viewpoint - points)
    return normals
