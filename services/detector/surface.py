"""Surface preparation: down-sampled points with consistently oriented unit normals.

Down-sampling and normal estimation are fusion's (one implementation, shared). Normals point
towards the viewpoint when it is known; otherwise their signs are made consistent over the
surface by propagation along a minimum spanning tree of the kNN graph (edges cost
``1 - |n_i . n_j|``, so the signs travel across smooth parts first, as in Hoppe et al. 1992),
computed without a per-point loop: every sign is the product of the relative signs on its path
to the root, gathered by pointer jumping. Each connected part is then turned so that most of its
normals point away from its centroid (outwards), or up (+z) where that is unclear.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from telepick.fusion.cloud import Cloud
from telepick.fusion.normals import estimate_normals, neighbours
from telepick.fusion.voxelize import voxel_down_sample

__all__ = ["downsample", "orient_consistently", "surface_normals"]


def downsample(points: np.ndarray, voxel_m: float, *, colours: np.ndarray | None = None, normals: np.ndarray | None = None) -> Cloud:
    """One averaged point (colour, normal) per occupied voxel."""
    cloud = Cloud(
        np.asarray(points, dtype=np.float64),
        None if colours is None else np.asarray(colours, dtype=np.uint8),
        None if normals is None else np.asarray(normals, dtype=np.float64),
    )
    return voxel_down_sample(cloud, voxel_m)


def surface_normals(
    points: np.ndarray,
    tree: cKDTree,
    *,
    radius_m: float,
    knn: int = 16,
    viewpoint: np.ndarray | None = None,
    workers: int = -1,
) -> np.ndarray:
    """Unit normals (N, 3) from each point's neighbourhood, oriented (see the module doc);
    ``workers``: the neighbour query's threads at most (-1: every core)."""
    index = neighbours(tree, points, k=knn, radius_m=radius_m, workers=workers)
    normals = estimate_normals(points, index, viewpoint=viewpoint)
    if viewpoint is None:
        normals = orient_consistently(normals, index, points=points)
    return normals


def orient_consistently(normals: np.ndarray, index: np.ndarray, *, points: np.ndarray | None = None) -> np.ndarray:
    """Flip normals so that neighbours agree, then each connected part faces outwards.

    Outwards: away from the part's centroid (right for a whole object and for the seen side of
    one); without ``points``, or where that says little, +z (a cell modelled with z up).
    """
    n, k = index.shape
    rows = np.repeat(np.arange(n), k)
    cols = index.ravel()
    keep = rows != cols
    rows, cols = rows[keep], cols[keep]
    cost = 1.0 - np.abs(np.einsum("ij,ij->i", normals[rows], normals[cols])) + 1e-6
    # A virtual root (index n) joined to one point of every connected part makes one tree.
    graph = coo_matrix((cost, (rows, cols)), shape=(n, n)).tocsr()
    parts, labels = connected_components(graph, directed=False)
    firsts = np.unique(labels, return_index=True)[1]
    rows = np.r_[rows, np.full(len(firsts), n)]
    cols = np.r_[cols, firsts]
    cost = np.r_[cost, np.full(len(firsts), 10.0)]
    graph = coo_matrix((cost, (rows, cols)), shape=(n + 1, n + 1)).tocsr()
    tree = minimum_spanning_tree(graph)
    _, parent = breadth_first_order(tree, n, directed=False, return_predecessors=True)
    parent = np.where(parent < 0, n, parent)  # the root (and anything unreached) hangs from the root
    padded = np.vstack([normals, np.zeros((1, 3))])
    relative = np.where(np.einsum("ij,ij->i", padded, padded[parent]) < 0, -1.0, 1.0)
    relative[n] = 1.0
    relative[parent == n] = 1.0
    sign, up = relative.copy(), parent.copy()
    for _ in range(int(np.ceil(np.log2(n + 2))) + 1):
        sign = sign * sign[up]
        up = up[up]
    oriented = normals * sign[:n, None]
    upward = np.bincount(labels, oriented[:, 2], minlength=parts)
    if points is not None:
        count = np.maximum(np.bincount(labels, minlength=parts), 1)
        centres = np.stack([np.bincount(labels, points[:, a], minlength=parts) for a in range(3)], axis=1) / count[:, None]
        away = np.einsum("ij,ij->i", oriented, points - centres[labels])
        outward = np.bincount(labels, np.sign(away), minlength=parts) / count
        upward = np.where(np.abs(outward) > 0.2, outward, upward)
    oriented[upward[labels] < 0] *= -1.0
    return oriented
