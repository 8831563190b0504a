"""SHOT and colour SHOT descriptors (Tombari, Salti, Di Stefano 2010/2011), batched.

Local reference frame (repeatable, with sign disambiguation): the eigenvectors of the distance-
weighted covariance ``sum (R - d_i) (q_i - p)(q_i - p)^T`` of the neighbours ``q_i`` within ``R`` of
the keypoint ``p``; ``x`` the largest, ``z`` the smallest, each pointed to the side that holds
most of the neighbours, ``y = z x x``.

Descriptor: the sphere of radius ``R`` is split into 32 volumes (8 azimuth x 2 elevation x 2
radial); each holds an 11-bin histogram of ``cos`` between a neighbour's normal and the frame's
``z`` (352 values), and for colour SHOT a 31-bin histogram of the CIELab L1 distance between the
neighbour's colour and the keypoint's (992 more; 1344 in all). Every neighbour is spread over the
adjacent bins by quadrilinear interpolation (azimuth, elevation, radius, histogram bin), and the
whole vector is scaled to unit length, so squared distances between descriptors lie in [0, 4].
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy.spatial import cKDTree

from .keypoints import radius_neighbours

__all__ = [
    "COLOUR_BINS",
    "azimuth_invariant",
    "SHAPE_BINS",
    "SHOT_COLOUR_LENGTH",
    "SHOT_LENGTH",
    "local_reference_frames",
    "rgb_to_lab",
    "shape_part",
    "shot_descriptors",
]

AZIMUTH, ELEVATION, RADIAL = 8, 2, 2
SPATIAL = AZIMUTH * ELEVATION * RADIAL  # 32
SHAPE_BINS, COLOUR_BINS = 11, 31
SHOT_LENGTH = SPATIAL * SHAPE_BINS  # 352
SHOT_COLOUR_LENGTH = SHOT_LENGTH + SPATIAL * COLOUR_BINS  # 1344
_LEAST_RUN = 256  # keypoints a run on a thread of its own holds at least (fewer: not worth the thread)


def rgb_to_lab(colours: np.ndarray) -> np.ndarray:
    """CIELab (D65) of uint8 sRGB colours, (N, 3) float: L in [0, 100], a and b about +-128."""
    c = np.asarray(colours, dtype=np.float64) / 255.0
    linear = np.where(c > 0.04045, ((c + 0.055) / 1.055) ** 2.4, c / 12.92)
    m = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
    xyz = linear @ m.T / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > 0.008856, np.cbrt(xyz), 7.787 * xyz + 16.0 / 116.0)
    return np.stack([116.0 * f[:, 1] - 16.0, 500.0 * (f[:, 0] - f[:, 1]), 200.0 * (f[:, 1] - f[:, 2])], axis=1)


def local_reference_frames(
    points: np.ndarray,
    keypoints: np.ndarray,
    *,
    radius_m: float,
    tree: cKDTree | None = None,
    max_neighbours: int = 0,
    normals: np.ndarray | None = None,
    keypoint_normals: np.ndarray | None = None,
    min_normal_cos: float | None = None,
    workers: int = -1,
) -> np.ndarray:
    """(K, 3, 3) frames, rows ``x, y, z`` in the points' frame (so ``local = L @ (q - p)``).

    With ``normals`` and ``keypoint_normals``, ``z`` takes the keypoint normal's side (signed
    normals are more repeatable than a majority vote on a nearly flat patch), and with
    ``min_normal_cos`` neighbours whose normal turns away from the keypoint's by more than that
    are left out of the support: a sensor never sees a surface and its back together, so a
    template's support then matches what a view of it shows. ``workers``: the k-d tree
    queries' threads (-1: every core).
    """
    tree = tree or cKDTree(points)
    owner, index = radius_neighbours(tree, keypoints, radius_m, max_neighbours=max_neighbours, workers=workers)
    owner, index = _facing(owner, index, normals, keypoint_normals, min_normal_cos)
    return _frames(points, keypoints, owner, index, radius_m, normals_z=keypoint_normals)


def _facing(
    owner: np.ndarray,
    index: np.ndarray,
    normals: np.ndarray | None,
    keypoint_normals: np.ndarray | None,
    min_normal_cos: float | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Drop the neighbours whose normal faces away from their keypoint's (see above)."""
    if min_normal_cos is None or normals is None or keypoint_normals is None:
        return owner, index
    keep = np.einsum("ij,ij->i", normals[index], keypoint_normals[owner]) >= min_normal_cos
    return owner[keep], index[keep]


def _frames(
    points: np.ndarray,
    keypoints: np.ndarray,
    owner: np.ndarray,
    index: np.ndarray,
    radius_m: float,
    *,
    normals_z: np.ndarray | None = None,
) -> np.ndarray:
    k = len(keypoints)
    d = points[index] - keypoints[owner]
    w = np.maximum(radius_m - np.linalg.norm(d, axis=1), 0.0)
    total = np.maximum(np.bincount(owner, w, minlength=k), 1e-300)
    cov = np.empty((k, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.bincount(owner, w * d[:, a] * d[:, b], minlength=k) / total
    _, vectors = np.linalg.eigh(cov)  # ascending eigenvalues, vectors in columns
    x, z = vectors[:, :, 2].copy(), vectors[:, :, 0].copy()
    counts = np.bincount(owner, minlength=k)
    for axis in (x, z):
        positive = np.bincount(owner, (np.einsum("ij,ij->i", d, axis[owner]) >= 0).astype(np.float64), minlength=k)
        flip = positive < counts - positive
        axis[flip] *= -1.0
    if normals_z is not None:
        z *= np.where(np.einsum("ij,ij->i", z, normals_z) < 0, -1.0, 1.0)[:, None]
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def _interpolate(value: np.ndarray, bins: int, *, circular: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lower bin, upper bin and the upper bin's weight for values in bin units (centres at i)."""
    if circular:
        lower = np.floor(value)
        frac = value - lower
        lower = lower.astype(np.int64) % bins
        return lower, (lower + 1) % bins, frac
    value = np.clip(value, 0.0, bins - 1)
    lower = np.minimum(np.floor(value).astype(np.int64), bins - 1)
    return lower, np.minimum(lower + 1, bins - 1), value - lower


def _corners(value: np.ndarray, bins: int, *, circular: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_interpolate` as ``(n, 2)`` bins (lower, upper) and their weights."""
    lower, upper, frac = _interpolate(value, bins, circular=circular)
    return np.stack([lower, upper], axis=1), np.stack([1.0 - frac, frac], axis=1)


def shot_descriptors(
    points: np.ndarray,
    normals: np.ndarray,
    keypoints: np.ndarray,
    *,
    radius_m: float,
    lab: np.ndarray | None = None,
    keypoint_lab: np.ndarray | None = None,
    frames: np.ndarray | None = None,
    tree: cKDTree | None = None,
    max_neighbours: int = 0,
    frame_radius_m: float | None = None,
    keypoint_normals: np.ndarray | None = None,
    min_normal_cos: float | None = None,
    chunk: int = 65_536,
    workers: int = -1,
    threads: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """``(descriptors, frames)``: (K, 1344) colour SHOT with ``lab`` colours, else (K, 352) SHOT.

    ``keypoint_lab`` is each keypoint's own colour (default: its nearest point's).
    ``frame_radius_m`` (default ``radius_m``) is the frame's support: larger than the
    descriptor's, it makes the frame far steadier under keypoint shifts and noise. With
    ``keypoint_normals`` and ``min_normal_cos`` the supports leave out surfaces facing away
    (see :func:`local_reference_frames`). ``workers``: the k-d tree queries' threads (-1: every core).
    ``threads``: the keypoints are split into that many runs on threads of their own (their
    array work lets go of the GIL: a view's 1556 colour SHOT, 1.5x on two), each run's
    queries on one; a keypoint's descriptor is its own, so the same as in one run (to the
    float32 they are stored in).
    """
    tree = tree or cKDTree(points)
    k = len(keypoints)
    if threads > 1 and k >= 2 * _LEAST_RUN:
        def run(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return shot_descriptors(
                points, normals, keypoints[rows], radius_m=radius_m, lab=lab,
                keypoint_lab=None if keypoint_lab is None else keypoint_lab[rows],
                frames=None if frames is None else frames[rows], tree=tree, max_neighbours=max_neighbours,
                frame_radius_m=frame_radius_m, keypoint_normals=None if keypoint_normals is None else keypoint_normals[rows],
                min_normal_cos=min_normal_cos, chunk=chunk, workers=1,
            )  # fmt: skip

        with ThreadPoolExecutor(threads) as pool:
            runs = list(pool.map(run, np.array_split(np.arange(k), min(threads, k // _LEAST_RUN))))
        return np.concatenate([d for d, _ in runs]), np.concatenate([f for _, f in runs])
    owner, index = radius_neighbours(tree, keypoints, radius_m, max_neighbours=max_neighbours, workers=workers)
    owner, index = _facing(owner, index, normals, keypoint_normals, min_normal_cos)
    if frames is None:
        if frame_radius_m is None or frame_radius_m == radius_m:
            frames = _frames(points, keypoints, owner, index, radius_m, normals_z=keypoint_normals)
        else:
            frames = local_reference_frames(
                points, keypoints, radius_m=frame_radius_m, tree=tree, max_neighbours=max_neighbours,
                normals=normals, keypoint_normals=keypoint_normals, min_normal_cos=min_normal_cos, workers=workers,
            )  # fmt: skip
    colour = lab is not None
    if colour and keypoint_lab is None:
        _, nearest = tree.query(keypoints, workers=workers)
        keypoint_lab = lab[nearest]
    length = SHOT_COLOUR_LENGTH if colour else SHOT_LENGTH
    out = np.zeros(k * length)
    for start in range(0, len(owner), chunk):
        o, i = owner[start : start + chunk], index[start : start + chunk]
        frame = frames[o]
        local = np.einsum("nij,nj->ni", frame, points[i] - keypoints[o])
        distance = np.sqrt(np.einsum("ni,ni->n", local, local))
        # Spatial coordinates in bin units; each neighbour's 8 (azimuth, elevation, radius)
        # corners with their weights, as (n, 2, 2, 2) outer products.
        azimuth = (np.arctan2(local[:, 1], local[:, 0]) + np.pi) / (2 * np.pi / AZIMUTH) - 0.5
        elevation = (np.arcsin(np.clip(local[:, 2] / np.maximum(distance, 1e-12), -1, 1)) + np.pi / 2) / (np.pi / ELEVATION) - 0.5
        radial = distance / radius_m * RADIAL - 0.5
        a, wa = _corners(azimuth, AZIMUTH, circular=True)
        e, we = _corners(elevation, ELEVATION)
        r, wr = _corners(radial, RADIAL)
        spatial_index = ((a[:, :, None, None] * ELEVATION + e[:, None, :, None]) * RADIAL + r[:, None, None, :]).reshape(-1, 8)
        spatial_weight = (wa[:, :, None, None] * we[:, None, :, None] * wr[:, None, None, :]).reshape(-1, 8)
        # Pairs come grouped by keypoint: each chunk fills its own keypoints' rows of ``out``.
        low, high = int(o.min()), int(o.max()) + 1
        rows = out[low * length : high * length]
        base = (o - low) * length
        # Shape: cos between the neighbour's normal and the frame's z, 11 bins over [-1, 1].
        cosine = np.einsum("ni,ni->n", normals[i], frame[:, 2])
        c, wc = _corners((cosine + 1.0) / 2.0 * SHAPE_BINS - 0.5, SHAPE_BINS)
        flat = (base[:, None] + spatial_index * SHAPE_BINS)[:, :, None] + c[:, None, :]
        rows += np.bincount(flat.ravel(), (spatial_weight[:, :, None] * wc[:, None, :]).ravel(), minlength=len(rows))
        if colour:
            delta = np.abs(lab[i] - keypoint_lab[o])
            distance_c = np.clip(delta[:, 0] / 100.0 + delta[:, 1] / 254.0 + delta[:, 2] / 254.0, 0.0, 1.0)
            h, wh = _corners(distance_c * COLOUR_BINS - 0.5, COLOUR_BINS)
            flat = (base[:, None] + SHOT_LENGTH + spatial_index * COLOUR_BINS)[:, :, None] + h[:, None, :]
            rows += np.bincount(flat.ravel(), (spatial_weight[:, :, None] * wh[:, None, :]).ravel(), minlength=len(rows))
    descriptors = out.reshape(k, length)
    norm = np.linalg.norm(descriptors, axis=1, keepdims=True)
    descriptors /= np.where(norm > 0, norm, 1.0)
    return descriptors.astype(np.float32), frames


def shape_part(descriptors: np.ndarray) -> np.ndarray:
    """The SHOT (352) part of colour SHOT descriptors, scaled to unit length again."""
    shape = np.array(descriptors[:, :SHOT_LENGTH], dtype=np.float32)
    norm = np.linalg.norm(shape, axis=1, keepdims=True)
    return shape / np.where(norm > 0, norm, 1.0)


def azimuth_invariant(descriptors: np.ndarray) -> np.ndarray:
    """SHOT (or colour SHOT) made independent of the frame's ``x`` axis, unit length again.

    The ``x`` axis of a SHOT frame is the weak part of it on noisy, nearly symmetric patches
    (it flips or wanders by tens of degrees), and it only decides where the 8 azimuth sectors
    start. Replacing each ring of 8 sectors by the magnitudes of its discrete Fourier transform
    (5 values) keeps how the histograms vary around ``z`` but not where that variation starts,
    so a turned ``x`` no longer changes the descriptor. (K, 1344) -> (K, 840), (K, 352) -> (K, 220).
    """
    k = len(descriptors)
    parts = [descriptors[:, :SHOT_LENGTH].reshape(k, AZIMUTH, ELEVATION, RADIAL, SHAPE_BINS)]
    if descriptors.shape[1] == SHOT_COLOUR_LENGTH:
        parts.append(descriptors[:, SHOT_LENGTH:].reshape(k, AZIMUTH, ELEVATION, RADIAL, COLOUR_BINS))
    out = np.concatenate([np.abs(np.fft.rfft(p, axis=1)).reshape(k, -1) for p in parts], axis=1)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return (out / np.where(norm > 0, norm, 1.0)).astype(np.float32)
