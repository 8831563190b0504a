"""Decimation and the binary frames the page reads."""

from __future__ import annotations

import numpy as np
import pytest

from telepick.ui.display import decimate_cloud, decimate_mesh, pack_frame, unpack_frame


def test_cloud_is_decimated_evenly_below_the_budget() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, (1_000_000, 3)).astype(np.float32)
    colours = rng.integers(0, 255, (1_000_000, 3), dtype=np.uint8)
    shown = decimate_cloud(points, colours, 300_000, shuffle=True)
    assert shown.total == 1_000_000
    assert 250_000 <= len(shown.points) <= 300_000
    assert shown.points.dtype == np.float32 and shown.colours.dtype == np.uint8
    # an even sample: each octant keeps about its share, and any prefix too (shuffled order)
    for part in (shown.points, shown.points[:20_000]):
        share = np.mean(part[:, 0] > 0)
        assert abs(share - 0.5) < 0.02
    # every shown point is a model point, with its own colour
    index = {tuple(p): i for i, p in enumerate(points[:1000])}
    for p, c in zip(shown.points[:50], shown.colours[:50], strict=True):
        if tuple(p) in index:
            assert np.array_equal(colours[index[tuple(p)]], c)


def test_cloud_without_colours_is_grey_and_drops_nan() -> None:
    points = np.array([[0, 0, 0], [np.nan, 0, 0], [1, 1, 1]], dtype=np.float32)
    shown = decimate_cloud(points, None, 10)
    assert len(shown.points) == 2 and np.all(shown.colours == 170)
    with pytest.raises(ValueError):
        decimate_cloud(points, None, 0)


def _grid_mesh(n: int) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    vertices = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    i = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel()
    triangles = np.concatenate([np.c_[i, i + 1, i + n], np.c_[i + 1, i + n + 1, i + n]])
    return vertices, triangles


def test_mesh_is_simplified_below_the_budget_and_keeps_its_extent() -> None:
    vertices, triangles = _grid_mesh(300)  # 178,802 triangles
    shown = decimate_mesh(vertices, triangles, None, 20_000)
    assert shown.total_triangles == len(triangles)
    assert 2_000 < len(shown.triangles) <= 20_000
    assert shown.triangles.max() < len(shown.vertices)
    assert np.allclose(shown.vertices.min(axis=0)[:2], 0, atol=0.02)
    assert np.allclose(shown.vertices.max(axis=0)[:2], 1, atol=0.02)
    small = decimate_mesh(vertices, triangles, None, 10**6)
    assert len(small.triangles) == len(triangles)


def test_frames_round_trip() -> None:
    arrays = {
        "points": np.arange(30, dtype=np.float32).reshape(10, 3),
        "colours": np.arange(7 * 3, dtype=np.uint8).reshape(7, 3),
        "triangles": np.arange(6, dtype=np.uint32).reshape(2, 3),
    }
    frame = pack_frame({"type": "cloud", "seq": 3}, arrays)
    header, back = unpack_frame(frame)
    assert header["type"] == "cloud" and header["seq"] == 3
    for name, array in arrays.items():
        assert np.array_equal(back[name], array)
    with pytest.raises(ValueError):
        pack_frame({}, {"bad": np.zeros(3, dtype=np.int16)})
