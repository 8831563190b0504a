"""Correspondences, 3D Hough voting in local reference frames, and one pose per vote cluster.

Correspondences: each scene descriptor's nearest template descriptor (one matrix product: for
unit vectors ``|a - b|^2 = 2 - 2 a.b``), kept when the squared distance is below the threshold.

Hough voting (Tombari & Di Stefano 2010): each template keypoint knows where the template's
reference point (its centroid) lies in its own local frame, ``v = L_m (c - p_m)``; a scene keypoint
matched to it votes for ``p_s + L_s^T v``. Votes of one instance pile up around its reference
point whatever its pose, since the frames turn with the object. Peaks are found greedily: the
vote with the most votes within ``bin_m`` is a peak, its votes form a cluster and leave the
space, until the peaks get too small.

Pose per cluster: every correspondence of a cluster proposes a whole pose from its two frames
(``R = L_s^T L_m``, ``t = p_s - R p_m``), as do Kabsch fits of random triples; the one that most
correspondences agree with wins and is refitted (Kabsch) to those that agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from telepick.transforms import rotation_angle_deg

from .arrays import unique_ints, unique_sorted

__all__ = [
    "Cluster",
    "apply_poses",
    "pose_residuals",
    "consensus_poses",
    "grid_peaks",
    "hough_clusters",
    "kabsch",
    "match_descriptors",
    "match_knn",
    "normal_poses",
    "normal_votes",
    "pose_of_cluster",
]


def match_descriptors(
    scene: np.ndarray, template: np.ndarray, *, max_squared_distance: float, chunk: int = 2048
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(scene_index, template_index, squared_distance)`` of the accepted nearest neighbours."""
    if len(scene) == 0 or len(template) == 0:
        empty = np.zeros(0, np.int64)
        return empty, empty, np.zeros(0)
    best = np.empty(len(scene), dtype=np.int64)
    similarity = np.empty(len(scene), dtype=np.float32)
    t = np.ascontiguousarray(template.T)
    for start in range(0, len(scene), chunk):
        dots = scene[start : start + chunk] @ t
        best[start : start + chunk] = np.argmax(dots, axis=1)
        similarity[start : start + chunk] = dots[np.arange(len(dots)), best[start : start + chunk]]
    squared = np.maximum(2.0 - 2.0 * similarity.astype(np.float64), 0.0)
    keep = np.flatnonzero(squared < max_squared_distance)
    return keep, best[keep], squared[keep]


@dataclass(frozen=True)
class Cluster:
    """Correspondences (indices into the match arrays) that voted for one reference point."""

    members: np.ndarray
    reference: np.ndarray  # the peak's position in the scene
    votes: int


def hough_clusters(
    scene_points: np.ndarray,
    scene_frames: np.ndarray,
    template_offsets: np.ndarray,
    *,
    bin_m: float,
    min_votes: int,
    max_clusters: int = 10,
) -> list[Cluster]:
    """Greedy peaks of the votes ``p_s + L_s^T v`` (one per correspondence).

    ``scene_points`` / ``scene_frames`` are the matched scene keypoints and their frames,
    ``template_offsets`` the matched template keypoints' ``v``.
    """
    if len(scene_points) < min_votes:
        return []
    votes = scene_points + np.einsum("nji,nj->ni", scene_frames, template_offsets)
    tree = cKDTree(votes)
    neighbours = tree.query_ball_point(votes, bin_m, workers=-1)
    support = np.fromiter((len(n) for n in neighbours), dtype=np.int64, count=len(votes))
    free = np.ones(len(votes), dtype=bool)
    clusters: list[Cluster] = []
    for peak in np.argsort(-support, kind="stable"):
        if len(clusters) >= max_clusters or support[peak] < min_votes:
            break
        if not free[peak]:
            continue
        members = np.asarray(neighbours[peak], dtype=np.int64)
        members = members[free[members]]
        if len(members) < min_votes:
            continue
        # Re-centre on the members' mean and gather again (a peak between two bins).
        centre = votes[members].mean(axis=0)
        members = np.asarray(tree.query_ball_point(centre, bin_m), dtype=np.int64)
        members = members[free[members]]
        if len(members) < min_votes:
            continue
        free[members] = False
        clusters.append(Cluster(members, centre, len(members)))
    return clusters


def apply_poses(poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(H, n, 3)``: the points moved by each of the poses ``(H, 4, 4)`` (one matrix product)."""
    h = len(poses)
    stacked = poses[:, :3, :3].transpose(2, 0, 1).reshape(3, 3 * h)  # [j, 3h + i] = R_h[i, j]
    return (points @ stacked).reshape(len(points), h, 3).transpose(1, 0, 2) + poses[:, None, :3, 3]


def pose_residuals(poses: np.ndarray, source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``(H, n)`` squared distances ``|R_h s_i + t_h - q_i|^2`` of paired points under every pose,
    as one product of (H, 15) by (15, n) (expanded square; no (H, n, 3) intermediate)."""
    h, n = len(poses), len(source)
    r, t = poses[:, :3, :3], poses[:, :3, 3]
    left = np.concatenate(
        [r.reshape(h, 9), np.einsum("hi,hij->hj", t, r), t, np.ones((h, 1)), np.einsum("hi,hi->h", t, t)[:, None]],
        axis=1,
    )
    right = np.concatenate(
        [
            -2.0 * (target[:, :, None] * source[:, None, :]).reshape(n, 9),  # -2 q^T R s
            2.0 * source,  # 2 t^T R s
            -2.0 * target,  # -2 t^T q
            (np.einsum("ni,ni->n", source, source) + np.einsum("ni,ni->n", target, target))[:, None],
            np.ones((n, 1)),
        ],
        axis=1,
    )
    return np.maximum(left @ right.T, 0.0)


def kabsch(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """4x4 ``target_from_source`` minimising the (weighted) squared distances; batched over a
    leading axis when given (H, n, 3) arrays."""
    batched = source.ndim == 3
    src = source if batched else source[None]
    dst = target if batched else target[None]
    w = np.ones(src.shape[:2]) if weights is None else (weights if batched else weights[None])
    total = np.maximum(w.sum(axis=1, keepdims=True), 1e-12)[..., None]  # no weight: any pose, not NaN
    cs = (w[..., None] * src).sum(axis=1, keepdims=True) / total
    cd = (w[..., None] * dst).sum(axis=1, keepdims=True) / total
    h = np.matmul((w[..., None] * (src - cs)).transpose(0, 2, 1), dst - cd)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.einsum("hij,hjk->hik", u, vt)))
    fix = np.ones((len(h), 3))
    fix[:, 2] = d
    rotation = np.einsum("hji,hj,hkj->hik", vt, fix, u)
    out = np.tile(np.eye(4), (len(h), 1, 1))
    out[:, :3, :3] = rotation
    out[:, :3, 3] = cd[:, 0] - np.einsum("hij,hj->hi", rotation, cs[:, 0])
    return out if batched else out[0]


def pose_of_cluster(
    scene_points: np.ndarray,
    scene_frames: np.ndarray,
    template_points: np.ndarray,
    template_frames: np.ndarray,
    *,
    inlier_m: float,
    random_triples: int = 64,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """``(scene_from_template, inlier mask)`` for one cluster's correspondences (n >= 1)."""
    n = len(scene_points)
    rotations = np.einsum("nji,njk->nik", scene_frames, template_frames)  # L_s^T L_m
    translations = scene_points - np.einsum("nij,nj->ni", rotations, template_points)
    hypotheses = np.tile(np.eye(4), (n, 1, 1))
    hypotheses[:, :3, :3], hypotheses[:, :3, 3] = rotations, translations
    if n >= 3 and random_triples > 0:
        rng = np.random.default_rng(seed)
        triples = np.stack([rng.choice(n, 3, replace=False) for _ in range(random_triples)])
        fitted = kabsch(template_points[triples], scene_points[triples])
        hypotheses = np.concatenate([hypotheses, fitted])
    moved = apply_poses(hypotheses, template_points)
    inliers = np.linalg.norm(moved - scene_points[None], axis=2) < inlier_m
    best = int(np.argmax(inliers.sum(axis=1)))
    mask = inliers[best]
    pose = hypotheses[best]
    if mask.sum() >= 3:
        refined = kabsch(template_points[mask], scene_points[mask])
        moved = template_points @ refined[:3, :3].T + refined[:3, 3]
        refined_mask = np.linalg.norm(moved - scene_points, axis=1) < inlier_m
        if refined_mask.sum() >= mask.sum():
            pose, mask = refined, refined_mask
    return pose, mask


# Engineered variants (used by the detector) ------------------------------------------------
def match_knn(
    scene: np.ndarray,
    template: np.ndarray,
    *,
    k: int,
    max_squared_distance: float,
    ratio: float = 0.0,
    chunk: int = 1024,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``k`` nearest template descriptors of each scene descriptor, flat.

    Kept when the squared distance is below ``max_squared_distance`` and, with ``ratio`` > 0,
    below ``(1 + ratio)`` times the scene descriptor's best squared distance (a relative
    threshold: on texture-less parts the true match is rarely the very nearest, but it is
    rarely far behind it either). Returns ``(scene_index, template_index, squared_distance)``.
    """
    if len(scene) == 0 or len(template) == 0:
        empty = np.zeros(0, np.int64)
        return empty, empty, np.zeros(0)
    k = min(k, len(template))
    t = np.ascontiguousarray(template.T)
    s_out, t_out, d_out = [], [], []
    for start in range(0, len(scene), chunk):
        dots = scene[start : start + chunk] @ t
        top = np.argpartition(-dots, k - 1, axis=1)[:, :k] if k < dots.shape[1] else np.tile(np.arange(k), (len(dots), 1))
        sim = np.take_along_axis(dots, top, axis=1).astype(np.float64)
        squared = np.maximum(2.0 - 2.0 * sim, 0.0)
        keep = squared < max_squared_distance
        if ratio > 0:
            keep &= squared <= (1.0 + ratio) * squared.min(axis=1, keepdims=True) + 1e-9
        rows, cols = np.nonzero(keep)
        s_out.append(rows + start)
        t_out.append(top[rows, cols])
        d_out.append(squared[rows, cols])
    return np.concatenate(s_out), np.concatenate(t_out), np.concatenate(d_out)


def _align_vectors(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, 3, 3) smallest rotations taking unit vectors ``a`` to ``b`` (Rodrigues)."""
    v = np.cross(a, b)
    c = np.einsum("ij,ij->i", a, b)
    vx = np.zeros((len(a), 3, 3))
    vx[:, 0, 1], vx[:, 0, 2], vx[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    vx[:, 1, 0], vx[:, 2, 0], vx[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    factor = 1.0 / np.maximum(1.0 + c, 1e-9)
    out = np.eye(3) + vx + np.einsum("nij,njk->nik", vx, vx) * factor[:, None, None]
    # Opposite vectors: a half turn about any axis perpendicular to a.
    opposite = c < -1.0 + 1e-9
    if opposite.any():
        axis = np.cross(a[opposite], [1.0, 0.0, 0.0])
        weak = np.linalg.norm(axis, axis=1) < 1e-6
        axis[weak] = np.cross(a[opposite][weak], [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        out[opposite] = 2.0 * np.einsum("ni,nj->nij", axis, axis) - np.eye(3)
    return out


def _about(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations by ``angle`` about unit ``axis`` (n, 3)."""
    x, y, z = axis.T
    c, s = np.cos(angle), np.sin(angle)
    C = 1.0 - c
    return np.stack(
        [
            np.stack([c + x * x * C, x * y * C - z * s, x * z * C + y * s], axis=-1),
            np.stack([y * x * C + z * s, c + y * y * C, y * z * C - x * s], axis=-1),
            np.stack([z * x * C - y * s, z * y * C + x * s, c + z * z * C], axis=-1),
        ],
        axis=1,
    )


def normal_votes(
    scene_points: np.ndarray,
    scene_normals: np.ndarray,
    template_points: np.ndarray,
    template_normals: np.ndarray,
    reference: np.ndarray,
    *,
    steps: int,
) -> np.ndarray:
    """Reference-point votes ``(n * steps, 3)`` of correspondences of oriented points.

    A correspondence of oriented points fixes a pose up to a turn about the normal: it aligns
    the normals and tries ``steps`` turns. Each pose votes where it puts the template's
    reference point ``c`` (the Hough vote of Tombari & Di Stefano with the frame's unstable
    ``x`` axis swept instead of trusted), so the votes of one instance meet at its reference
    point; :func:`normal_poses` gives the poses of chosen votes. Vote ``i * steps + j`` is
    correspondence ``i``'s ``j``-th turn, ``R_ij (c - p_m) + p_s`` with ``R_ij`` the ``j``-th
    turn about the scene normal after the normals' alignment: the aligned offset turned by
    Rodrigues' formula, no rotation matrix per vote (most votes fall outside every peak; only a
    peak's poses are made).
    """
    n = len(scene_points)
    offset = np.einsum("nij,nj->ni", _align_vectors(template_normals, scene_normals), reference - template_points)
    angles = np.arange(steps) * (2.0 * np.pi / steps)
    c, s = np.cos(angles)[None, :, None], np.sin(angles)[None, :, None]
    axis = scene_normals
    along = axis * np.einsum("ni,ni->n", axis, offset)[:, None]
    votes = (offset - along)[:, None] * c + np.cross(axis, offset)[:, None] * s + (along + scene_points)[:, None]
    return votes.reshape(n * steps, 3)


def normal_poses(
    scene_points: np.ndarray,
    scene_normals: np.ndarray,
    template_points: np.ndarray,
    template_normals: np.ndarray,
    which: np.ndarray,
    *,
    steps: int,
) -> np.ndarray:
    """The poses ``(len(which), 4, 4)`` of votes ``which`` (flat ``i * steps + j``, see
    :func:`normal_votes`)."""
    which = np.asarray(which, dtype=np.int64)
    i, j = which // steps, which % steps
    align = _align_vectors(template_normals[i], scene_normals[i])
    rotations = np.einsum("nij,njk->nik", _about(scene_normals[i], j * (2.0 * np.pi / steps)), align)
    poses = np.tile(np.eye(4), (len(which), 1, 1))
    poses[:, :3, :3] = rotations
    poses[:, :3, 3] = scene_points[i] - np.einsum("nij,nj->ni", rotations, template_points[i])
    return poses


def grid_peaks(votes: np.ndarray, owners: np.ndarray, *, bin_m: float, min_votes: int, max_peaks: int) -> list[np.ndarray]:
    """Greedy peaks of a 3D voting grid: each the votes in a 3x3x3 block of bins.

    A block's strength is the number of distinct ``owners`` (correspondences) that voted in it,
    so one correspondence's swept turns count once. Peaks are taken strongest first; the bins of
    a taken block are spent. Each peak is its votes' indices, ascending.
    """
    if len(votes) == 0:
        return []
    cells = np.floor(votes / bin_m).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 3
    flat = ((cells[:, 0] + 1) * dims[1] + cells[:, 1] + 1) * dims[2] + cells[:, 2] + 1
    # One vote per (cell, owner).
    span = int(owners.max()) + 1
    pair_code = unique_ints(flat * span + owners)  # sorted: by cell, then owner
    pair_cell = pair_code // span
    keys, pair_start, counts = unique_sorted(pair_cell, return_index=True, return_counts=True)
    offsets = np.array([(a * dims[1] + b) * dims[2] + c for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)])
    neighbour = keys[:, None] + offsets[None]
    at = np.searchsorted(keys, neighbour)
    at = np.minimum(at, len(keys) - 1)
    present = keys[at] == neighbour
    block = np.where(present, counts[at], 0).sum(axis=1)
    spent = np.zeros(len(keys), dtype=bool)
    order = np.argsort(-block, kind="stable")
    peaks: list[np.ndarray] = []
    # The votes grouped by cell (each cell's votes a slice, ascending within it).
    vote_key = np.searchsorted(keys, flat)
    by_cell = np.argsort(vote_key, kind="stable")
    vote_start = np.searchsorted(vote_key[by_cell], np.arange(len(keys) + 1))
    pair_start = np.r_[pair_start, len(pair_code)]

    def gather(live: np.ndarray, start: np.ndarray, values: np.ndarray) -> np.ndarray:
        return np.concatenate([values[start[k] : start[k + 1]] for k in live]) if len(live) else values[:0]

    for peak in order:
        if len(peaks) >= max_peaks or block[peak] < min_votes:
            break
        if spent[peak]:
            continue
        cells_here = at[peak][present[peak]]
        live = cells_here[~spent[cells_here]]
        if unique_ints(gather(live, pair_start, pair_code) % span).size < min_votes:
            continue
        spent[cells_here] = True
        peaks.append(np.sort(gather(live, vote_start, by_cell)))
    return peaks


def consensus_poses(
    poses: np.ndarray,
    scene_points: np.ndarray,
    template_points: np.ndarray,
    *,
    inlier_m: float,
    count: int,
    distinct_deg: float = 20.0,
    distinct_m: float = 0.01,
) -> list[tuple[np.ndarray, int]]:
    """Up to ``count`` distinct poses that most correspondences agree with, each Kabsch-refitted.

    ``poses`` are candidate poses; ``scene_points`` / ``template_points`` the correspondences
    they are checked against (a correspondence agrees when the pose maps its template point
    within ``inlier_m`` of its scene point).
    """
    if len(poses) == 0:
        return []
    agree = pose_residuals(poses, template_points, scene_points) < inlier_m**2
    votes = agree.sum(axis=1)
    out: list[tuple[np.ndarray, int]] = []
    for h in np.argsort(-votes, kind="stable"):
        if len(out) >= count or votes[h] < 1:
            break
        pose = poses[h]
        if any(_close(pose, other, distinct_deg, distinct_m) for other, _ in out):
            continue
        mask = agree[h]
        if mask.sum() >= 4:
            refit = kabsch(template_points[mask], scene_points[mask])
            moved_r = template_points @ refit[:3, :3].T + refit[:3, 3]
            if (np.sum((moved_r - scene_points) ** 2, axis=1) < inlier_m**2).sum() >= mask.sum():
                pose = refit
        out.append((pose, int(votes[h])))
    return out


def _close(a: np.ndarray, b: np.ndarray, degrees: float, metres: float) -> bool:
    angle = rotation_angle_deg(a[:3, :3].T @ b[:3, :3])
    return bool(angle < degrees and np.linalg.norm(a[:3, 3] - b[:3, 3]) < metres)
