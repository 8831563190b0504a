"""Prepared templates kept on disk: read back equal, keyed by inputs and settings, never fatal."""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from telepick.cli import main as telepick
from telepick.detector.config import DetectionConfig
from telepick.detector.detector import Detector, PreparedTemplate
from telepick.detector.template_cache import TemplateCache, default_cache_dir
from telepick.fusion.cloud import Cloud
from telepick.robot.assets import asset_path, object_catalogue

BoxSurface = Callable[[np.ndarray, float], tuple[np.ndarray, np.ndarray]]


def _assert_same(a: PreparedTemplate, b: PreparedTemplate) -> None:
    for f in dataclasses.fields(PreparedTemplate):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name in ("name", "cache"):
            continue
        if f.name == "tree":
            probe = np.random.default_rng(1).uniform(-0.05, 0.05, (200, 3))
            assert np.array_equal(x.query(probe)[1], y.query(probe)[1])
        elif isinstance(x, Cloud):
            for part in ("points", "colours", "normals"):
                assert (getattr(x, part) is None) == (getattr(y, part) is None), part
                if getattr(x, part) is not None:
                    assert np.array_equal(getattr(x, part), getattr(y, part)), part
        elif x is None or y is None:
            assert x is None and y is None, f.name
        else:
            assert np.array_equal(np.asarray(x), np.asarray(y)), f.name
            assert np.asarray(x).dtype == np.asarray(y).dtype, f.name


def test_a_stored_template_reads_back_as_prepared(tmp_path: Path, box_surface: BoxSurface) -> None:
    points, normals = box_surface(np.array([0.07, 0.05, 0.03]), 0.002)
    colours = np.tile(np.array([[200, 40, 40]], np.uint8), (len(points), 1))
    detector = Detector()
    cache = TemplateCache(tmp_path)
    first = cache.prepare(detector, "box", points, normals=normals, colours=colours)
    assert len(list(tmp_path.glob("*.npz"))) == 1
    again = cache.prepare(detector, "other name", points, normals=normals, colours=colours)
    assert again.name == "other name"
    _assert_same(first, again)
    _assert_same(detector.prepare_template("box", points, normals=normals, colours=colours), again)
    assert again.fine is not None and again.rests is not None and again.colours is not None


def test_a_template_with_its_mesh_reads_back_with_it(tmp_path: Path, box_surface: BoxSurface) -> None:
    points, normals = box_surface(np.array([0.06, 0.04, 0.03]), 0.003)
    vertices = np.array([[x, y, z] for x in (-0.03, 0.03) for y in (-0.02, 0.02) for z in (-0.015, 0.015)])
    triangles = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                          [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])  # fmt: skip
    detector, cache = Detector(), TemplateCache(tmp_path)
    first = cache.prepare(detector, "box", points, normals=normals, mesh=(vertices, triangles))
    again = cache.prepare(detector, "box", points, normals=normals, mesh=(vertices, triangles))
    _assert_same(first, again)
    assert again.mesh_vertices is not None and np.allclose(again.mesh_vertices, vertices)
    assert np.array_equal(again.mesh_triangles, triangles)
    bare = cache.prepare(detector, "box", points, normals=normals)  # another entry: no mesh
    assert bare.mesh_vertices is None and len(list(tmp_path.glob("*.npz"))) == 2


def test_the_key_follows_the_points_normals_colours_and_settings(tmp_path: Path, box_surface: BoxSurface) -> None:
    points, normals = box_surface(np.array([0.06, 0.04, 0.03]), 0.003)
    cache = TemplateCache(tmp_path)
    base = cache.key(DetectionConfig(), points, normals)
    assert cache.key(DetectionConfig(), points.copy(), normals.copy()) == base
    assert cache.key(DetectionConfig(), points + 1e-6, normals) != base
    assert cache.key(DetectionConfig(), points, None) != base
    assert cache.key(DetectionConfig(), points, normals, np.zeros((len(points), 3), np.uint8)) != base
    assert cache.key(DetectionConfig(voxel_m=0.005), points, normals) != base


def test_a_broken_entry_is_prepared_again_and_an_unwritable_cache_is_passed_by(
    tmp_path: Path, box_surface: BoxSurface, caplog: pytest.LogCaptureFixture
) -> None:
    points, normals = box_surface(np.array([0.06, 0.04, 0.03]), 0.003)
    detector = Detector()
    cache = TemplateCache(tmp_path / "cache")
    fresh = cache.prepare(detector, "box", points, normals=normals)
    [entry] = (tmp_path / "cache").glob("*.npz")
    entry.write_bytes(entry.read_bytes()[:1000])  # a run killed mid-write by hand, or a full disk
    with caplog.at_level(logging.WARNING, logger="telepick.detector"):
        again = cache.prepare(detector, "box", points, normals=normals)
    assert "unreadable" in caplog.text
    _assert_same(fresh, again)
    _assert_same(fresh, cache.prepare(detector, "box", points, normals=normals))  # rewritten whole
    caplog.clear()
    blocked = tmp_path / "a file"
    blocked.write_text("not a directory")
    with caplog.at_level(logging.WARNING, logger="telepick.detector"):
        kept = TemplateCache(blocked / "templates").prepare(detector, "box", points, normals=normals)
    assert "cannot write the template cache" in caplog.text
    _assert_same(fresh, kept)


def test_detect_keeps_its_templates_in_the_cache_and_finds_the_same(
    tmp_path: Path, part_scene: tuple[Path, np.ndarray], monkeypatch: pytest.MonkeyPatch
) -> None:
    """``telepick detect`` twice on one scene: the second run prepares nothing, reads the
    template back and reports the first's detections; ``--no-cache`` keeps nothing and finds
    the same."""
    assert default_cache_dir() == tmp_path / "cache" / "templates"  # the conftest's
    scene, _ = part_scene
    mesh = asset_path(object_catalogue()["tless_obj_06"])

    def run(*extra: str) -> dict:
        out = tmp_path / "detections.json"
        assert telepick(["detect", str(scene), "--template", f"part={mesh}", "--out", str(out), *extra]) == 0
        return json.loads(out.read_text())

    first = run()
    with monkeypatch.context() as patch:
        patch.setattr(Detector, "prepare_template", lambda *a, **k: pytest.fail("prepared again"))
        second = run()
    third = run("--no-cache", "--cache-dir", str(tmp_path / "unused"))
    assert len(list(default_cache_dir().glob("*.npz"))) == 1 and not (tmp_path / "unused").exists()
    assert first["detections"] and first["detections"] == second["detections"] == third["detections"]
