"""Detection on files, the same code as the service: a scene PLY and template files -> JSON.

``detect_files`` reads the scene (a cloud or a mesh's vertices, with colours and normals when it
has them), reads each template (mesh or cloud, through the object library's reader), runs the
:class:`~telepick.detector.detector.Detector` and returns the issue's JSON shape::

    {"detections": [{"name", "pose", "score", "fitness", "rmse"}], "time_s"}

with ``pose`` the row-major 4x4 ``scene_from_model``.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from telepick.errors import InputError

from .config import DetectionConfig, part_diameter
from .detector import Detector, Found
from .template_cache import TemplateCache

if TYPE_CHECKING:
    from telepick.objectdb.files import LoadedModel

__all__ = ["detect_files", "detections_json", "file_scale", "read_scene"]

log = logging.getLogger("telepick.detector")
MAX_PART_M = 5.0  # no template in metres is this large; one in millimetres is


def read_scene(path: Path | str) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """``(points, colours, normals)`` of a PLY/PCD cloud (or a mesh's vertices)."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError(f"cannot read scene {path}: no such file")
    cloud = o3d.io.read_point_cloud(str(path))
    if not cloud.has_points():
        mesh = o3d.io.read_triangle_mesh(str(path))
        if not mesh.has_vertices():
            raise InputError(f"cannot read scene {path}: no points in it (unreadable or empty)")
        cloud = o3d.geometry.PointCloud(mesh.vertices)
        if mesh.has_vertex_colors():
            cloud.colors = mesh.vertex_colors
        if mesh.has_vertex_normals():
            cloud.normals = mesh.vertex_normals
    points = np.asarray(cloud.points, dtype=np.float64)
    finite = np.isfinite(points).all(axis=1)
    colours = None
    if cloud.has_colors():
        colours = np.clip(np.rint(np.asarray(cloud.colors)[finite] * 255), 0, 255).astype(np.uint8)
    normals = np.asarray(cloud.normals)[finite] if cloud.has_normals() else None
    return points[finite], colours, normals


def file_scale(extents: list[np.ndarray]) -> float:
    """Metres per file unit, from the templates' extents: 0.001 (millimetres, as CAD and BOP
    meshes are) when one is over ``MAX_PART_M`` across, else 1. A part the arm picks is a few
    centimetres to a metre across, so no part in metres reaches that and none in millimetres
    falls below it."""
    largest = max((float(np.linalg.norm(e)) for e in extents), default=0.0)
    return 0.001 if largest > MAX_PART_M else 1.0


def detections_json(found: list[Found], time_s: float) -> dict:
    """The offline command's output for a list of instances."""
    return {
        "detections": [
            {
                "name": f.name,
                "pose": np.asarray(f.scene_from_model, dtype=float).tolist(),
                "score": round(float(f.score), 6),
                "fitness": round(float(f.fitness), 6),
                "rmse": round(float(f.rmse_m), 9),
            }
            for f in found
        ],
        "time_s": round(float(time_s), 4),
    }


def detect_files(
    scene_path: Path | str,
    templates: list[tuple[str, Path | str]],
    *,
    config: DetectionConfig | None = None,
    scale: float | None = None,
    viewpoint: np.ndarray | None = None,
    cache: TemplateCache | None = None,
) -> dict:
    """Detect the templates (``(name, file)`` pairs) in the scene file; the JSON as a dict.

    ``scale``: metres per file unit; None infers it from the templates (:func:`file_scale`).
    ``cache``: where prepared templates are kept between runs (None: prepared every time).
    ``time_s`` covers template preparation (or reading it from the cache) and detection (not
    file reading).
    """
    from telepick.objectdb.files import load_model

    if not templates:
        raise InputError("give at least one --template NAME=FILE")
    points, colours, normals = read_scene(scene_path)
    models = [(name, load_model(file)) for name, file in templates]
    if scale is None:
        scale = file_scale([np.ptp(m.points, axis=0) for _, m in models])
        if scale != 1.0:
            log.info("a template is over %.0f units across: the files are taken to be in millimetres", MAX_PART_M)
    points = points * scale
    viewpoint = None if viewpoint is None else np.asarray(viewpoint, dtype=float) * scale
    detector = Detector((config or DetectionConfig()).for_parts(part_diameter(m.points) * scale for _, m in models))
    prepare = detector.prepare_template if cache is None else functools.partial(cache.prepare, detector)
    start = time.perf_counter()
    # The scene and the templates are prepared side by side on the detection's threads (their
    # array work lets go of the GIL: 1.8x on five templates); each comes out as on one thread.
    with ThreadPoolExecutor(max(1, detector.config.workers)) as pool:
        scene_job = pool.submit(detector.prepare_scene, points, colours=colours, normals=normals, viewpoint=viewpoint)
        jobs = [
            pool.submit(prepare, name, m.points * scale, normals=m.normals, colours=m.colours, mesh=_mesh(m, scale))
            for name, m in models
        ]
        prepared = [job.result() for job in jobs]
        scene = scene_job.result()
    found = detector.detect(scene, prepared)
    elapsed = time.perf_counter() - start
    if scale != 1.0:  # back to the files' units
        for i, f in enumerate(found):
            pose = f.scene_from_model.copy()
            pose[:3, 3] /= scale
            found[i] = dataclasses.replace(f, scene_from_model=pose, rmse_m=f.rmse_m / scale)
    return detections_json(found, elapsed)


def _mesh(model: LoadedModel, scale: float) -> tuple[np.ndarray, np.ndarray] | None:
    """A template file's mesh (vertices scaled as its points), None for a cloud."""
    return None if model.mesh is None else (model.mesh[0] * scale, model.mesh[1])
