"""Detection on threads (``DetectionConfig.workers``) gives what one thread gives, bit for bit,
one worker keeps to one thread, and two workers' template jobs cast rays on one thread each."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import pytest
from scipy.spatial import cKDTree

from telepick.detector import descriptors, keypoints
from telepick.detector import detector as detector_module
from telepick.detector.config import DetectionConfig
from telepick.detector.detector import Detector, Found
from telepick.detector.rayfit import MeshRays
from telepick.detector.scenes import make_scene
from telepick.detector.threads import own_threads, sharing_cores
from telepick.objectdb.files import load_model
from telepick.robot.assets import asset_path, object_catalogue


def _same(a: list[Found], b: list[Found]) -> bool:
    return len(a) == len(b) and all(
        x.name == y.name and x.score == y.score and np.array_equal(x.scene_from_model, y.scene_from_model)
        and np.array_equal(x.support, y.support)
        for x, y in zip(a, b, strict=True)
    )


def test_two_workers_detect_exactly_what_one_does() -> None:
    # A packed single view (several instances per template, conflicts between templates).
    scene = make_scene(seed=0, objects=4, kind="view", elevation_deg=25.0, clutter=True)
    catalogue = object_catalogue()
    models = {name: load_model(asset_path(catalogue[name])) for name in ("tless_obj_19", "tless_obj_21")}
    grey = np.full((len(models["tless_obj_21"].points), 3), 128, np.uint8)

    def templates(detector: Detector) -> list:
        m19, m21 = models["tless_obj_19"], models["tless_obj_21"]
        return [
            # A colour template first: the next one (no colours, same supports) takes its scene
            # descriptors from colour SHOT on one thread; threads must decide the same.
            detector.prepare_template("c21", m21.points, normals=m21.normals, colours=grey),
            detector.prepare_template("tless_obj_19", m19.points, normals=m19.normals),
            detector.prepare_template("tless_obj_21", m21.points, normals=m21.normals),
        ]

    results = {}
    for workers in (2, 1):
        detector = Detector(DetectionConfig(workers=workers))
        prepared = templates(detector)
        view = detector.prepare_scene(scene.points, colours=scene.colours, normals=scene.normals)
        candidates = detector.candidates(view, prepared)
        results[workers] = (candidates, detector.resolve(candidates), [t.name for t in prepared])
    one, two = results[1], results[2]
    # Candidates come in template order, then each template's own order.
    names = [f.name for f in two[0]]
    assert names == sorted(names, key=two[2].index) and len(set(names)) >= 2
    assert _same(one[0], two[0])
    assert _same(one[1], two[1]) and len(one[1]) >= 2


def _spy_on_queries(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, int]]:
    """Every k-d tree query of the detector's modules from now on: (thread's name, its workers)."""
    threads: list[tuple[str, int]] = []

    class Spy(cKDTree):
        def query(self, *args: Any, workers: int = 1, **kwargs: Any) -> Any:
            threads.append((threading.current_thread().name, workers))
            return super().query(*args, workers=workers, **kwargs)

        def query_ball_point(self, *args: Any, workers: int = 1, **kwargs: Any) -> Any:
            threads.append((threading.current_thread().name, workers))
            return super().query_ball_point(*args, workers=workers, **kwargs)

    for module in (detector_module, descriptors, keypoints):
        monkeypatch.setattr(module, "cKDTree", Spy)
    return threads


def test_one_worker_keeps_its_queries_and_casts_on_one_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    # Deployed one instance per core (workers=1), an instance that takes a second core in its
    # large k-d tree queries or ray casts slows its neighbour: every one of them must ask for
    # one thread; with two workers the scene's large queries take two.
    queries = _spy_on_queries(monkeypatch)
    casts: list[int] = []
    cast = MeshRays.cast
    monkeypatch.setattr(MeshRays, "cast", lambda self, *a: casts.append(self.threads) or cast(self, *a))
    scene = make_scene(seed=1, objects=3, kind="view")
    name = scene.objects[0].name
    model = load_model(asset_path(object_catalogue()[name]))
    for workers in (1, 2):
        queries.clear()
        casts.clear()
        detector = Detector(DetectionConfig(workers=workers))
        view = detector.prepare_scene(scene.points, colours=scene.colours, normals=scene.normals)
        threads = {n for _, n in queries}
        if workers == 2:
            assert 2 in threads and not casts
            break
        template = detector.prepare_template(name, model.points, normals=model.normals, mesh=model.mesh)
        assert detector.detect(view, [template])  # found, fitted along the rays
        assert threads and {n for _, n in queries} == {1}
        assert casts and set(casts) == {1}


def test_two_workers_template_jobs_cast_on_one_thread_each(monkeypatch: pytest.MonkeyPatch) -> None:
    # Two workers hold both cores with the templates' jobs: a ray cast inside one that took two
    # threads more would only make the two jobs take turns. The scene's preparation, on the
    # caller's thread alone, still takes both for its queries.
    queries = _spy_on_queries(monkeypatch)
    casts: list[tuple[str, int]] = []
    cast = MeshRays.cast

    def spied(self: MeshRays, *args: Any) -> Any:
        casts.append((threading.current_thread().name, own_threads(self.threads)))
        return cast(self, *args)

    monkeypatch.setattr(MeshRays, "cast", spied)
    scene = make_scene(seed=1, objects=3, kind="view")
    detector = Detector(DetectionConfig(workers=2))
    view = detector.prepare_scene(scene.points, colours=scene.colours, normals=scene.normals)
    assert ("MainThread", 2) in queries
    catalogue = object_catalogue()
    templates = []
    for name in sorted({o.name for o in scene.objects})[:2]:
        model = load_model(asset_path(catalogue[name]))
        templates.append(detector.prepare_template(name, model.points, normals=model.normals, mesh=model.mesh))
    casts.clear()
    assert len({f.name for f in detector.detect(view, templates)}) == 2
    in_jobs = {n for thread, n in casts if thread.startswith("detect")}
    assert in_jobs == {1}  # fitted along the rays in the jobs, on one thread each


def test_sharing_cores_holds_on_its_own_thread_only() -> None:
    assert own_threads(4) == 4
    with sharing_cores():
        assert own_threads(4) == 1
        with ThreadPoolExecutor(1) as pool:  # another thread is not inside the block
            assert pool.submit(own_threads, 4).result() == 4
        with sharing_cores():
            assert own_threads(3) == 1
        assert own_threads(3) == 1  # the inner block left the outer one's setting
    assert own_threads(4) == 4
