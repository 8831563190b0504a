"""Mesh reconstruction: Screened Poisson (Open3D) with low-density trimming."""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from .baselines import to_open3d
from .cloud import Cloud

__all__ = ["TriangleMesh", "is_watertight", "poisson_mesh", "poisson_mesh_apart"]


@dataclass(frozen=True, slots=True)
class TriangleMesh:
    vertices: np.ndarray  # (V, 3) float64
    triangles: np.ndarray  # (T, 3) int32
    vertex_colours: np.ndarray | None  # (V, 3) uint8
    vertex_normals: np.ndarray | None  # (V, 3)

    def to_open3d(self):  # -> open3d.geometry.TriangleMesh
        import open3d as o3d

        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices), o3d.utility.Vector3iVector(self.triangles)
        )
        if self.vertex_colours is not None:
            mesh.vertex_colors = o3d.utility.Vector3dVector(self.vertex_colours / 255.0)
        if self.vertex_normals is not None:
            mesh.vertex_normals = o3d.utility.Vector3dVector(self.vertex_normals)
        return mesh


def poisson_mesh(cloud: Cloud, *, depth: int = 9, density_quantile: float = 0.05, scale: float = 1.1) -> TriangleMesh:
    """Screened Poisson surface of an oriented cloud; vertices below the density quantile go.

    Poisson closes every surface it is given, also across holes where nothing was seen; the
    vertices there have a low sampling density, so trimming the lowest ``density_quantile`` of
    them removes that invented surface (0 keeps the closed surface).
    """
    import open3d as o3d

    if cloud.normals is None:
        raise ValueError("Poisson reconstruction needs normals")
    if len(cloud) < 10:
        raise ValueError(f"Poisson reconstruction needs points, got {len(cloud)}")
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        to_open3d(cloud), depth=depth, scale=scale, linear_fit=False
    )
    densities = np.asarray(densities)
    if density_quantile > 0 and len(densities):
        mesh.remove_vertices_by_mask(densities < np.quantile(densities, density_quantile))
    mesh.compute_vertex_normals()
    colours = None
    if mesh.has_vertex_colors() and cloud.colours is not None:
        colours = np.clip(np.rint(np.asarray(mesh.vertex_colors) * 255.0), 0, 255).astype(np.uint8)
    return TriangleMesh(
        np.asarray(mesh.vertices).copy(),
        np.asarray(mesh.triangles).astype(np.int32),
        colours,
        np.asarray(mesh.vertex_normals).copy(),
    )


def poisson_mesh_apart(cloud: Cloud, **options: Any) -> TriangleMesh:
    """:func:`poisson_mesh` in a child process, for a caller that must stay responsive.

    Open3D's Poisson holds the GIL for its whole run (tens of seconds for a cell's model on two
    loaded cores): in the caller's process it would stop every other thread for that long, a
    service's event loop and its Zenoh callbacks among them. A child that dies (killed, out of
    memory) raises ``BrokenProcessPool`` here.
    """
    # spawn, not fork: forking a process that runs Zenoh's threads is not safe
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(poisson_mesh, cloud, **options).result()


def is_watertight(mesh: TriangleMesh) -> bool:
    """True if the surface is closed: every edge is shared by exactly two triangles, traversed
    in opposite directions (consistently oriented, no boundary, no non-manifold edge).

    Open3D's ``is_watertight`` also demands no self-intersection, and its test flags the thin
    near-touching triangles Poisson produces, so it rejects closed Poisson surfaces.
    """
    t = np.asarray(mesh.triangles, dtype=np.int64)
    if len(t) == 0:
        return False
    directed = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    n = int(t.max()) + 1
    forward = directed[:, 0] * n + directed[:, 1]
    if len(np.unique(forward)) != len(forward):
        return False  # a directed edge used twice: inconsistent orientation or non-manifold
    backward = directed[:, 1] * n + directed[:, 0]
    return bool(np.isin(backward, forward).all())
