"""Detection on threads (``DetectionConfig.workers``) gives what one thread gives, bit for bit."""

from __future__ import annotations

import numpy as np

from telepick.detector.config import DetectionConfig
from telepick.detector.detector import Detector, Found
from telepick.detector.scenes import make_scene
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
