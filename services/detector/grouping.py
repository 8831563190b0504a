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

__all__ = ["Cluster", "hough_clusters", "kabsch", "match_descriptors", "pose_of_cluster"]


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


def kabsch(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """4x4 ``target_from_source`` minimising the (weighted) squared distances; batched over a
    leading axis when given (H, n, 3) arrays."""
    batched = source.ndim == 3
    src = source if batched else source[None]
    dst = target if batched else target[None]
    w = np.ones(src.shape[:2]) if weights is None else (weights if batched else weights[None])
    total = w.sum(axis=1, keepdims=True)[..., None]
    cs = (w[..., None] * src).sum(axis=1, keepdims=True) / total
    cd = (w[..., None] * dst).sum(axis=1, keepdims=True) / total
    h = np.einsum("hn,hni,hnj->hij", w, src - cs, dst - cd)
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
    moved = np.einsum("hij,nj->hni", hypotheses[:, :3, :3], template_points) + hypotheses[:, None, :3, 3]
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
