"""Segmenting the operator's selection: plane removal and Euclidean clusters on known geometry."""

from __future__ import annotations

import numpy as np
import pytest

from telepick.objectdb.segment import (
    Box,
    EmptySelectionError,
    segment_selection,
    template_from_selection,
)


def scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A table plane with two boxes on it; returns (points, mask of box A, mask of box B)."""
    rng = np.random.default_rng(0)
    g = np.arange(-0.3, 0.3, 0.004)
    xx, yy = np.meshgrid(g, g)
    table = np.c_[xx.ravel(), yy.ravel(), np.zeros(xx.size)]

    def box(centre: tuple[float, float], size: float) -> np.ndarray:
        s = np.arange(-size / 2, size / 2 + 1e-9, 0.003)
        a, b = np.meshgrid(s, s)
        faces = []
        for axis in range(3):
            for sign in (-1, 1):
                f = np.zeros((a.size, 3))
                others = [i for i in range(3) if i != axis]
                f[:, others[0]], f[:, others[1]], f[:, axis] = a.ravel(), b.ravel(), sign * size / 2
                faces.append(f)
        pts = np.concatenate(faces) + [centre[0], centre[1], size / 2]
        return pts[pts[:, 2] > 0.002]  # the bottom face rests on the table

    a, b = box((0.0, 0.0), 0.06), box((0.15, 0.0), 0.05)
    points = np.concatenate([table, a, b]) + rng.normal(0, 0.0005, (len(table) + len(a) + len(b), 3))
    mask_a = np.r_[np.zeros(len(table), bool), np.ones(len(a), bool), np.zeros(len(b), bool)]
    mask_b = np.r_[np.zeros(len(table) + len(a), bool), np.ones(len(b), bool)]
    return points, mask_a, mask_b


def test_box_selection_removes_the_table_and_keeps_the_object() -> None:
    points, mask_a, _ = scene()
    result = segment_selection(points, box=Box.from_min_max([-0.06, -0.06, -0.01], [0.06, 0.06, 0.1]))
    chosen = np.zeros(len(points), bool)
    chosen[result.indices] = True
    assert result.plane is not None and abs(abs(result.plane[2]) - 1) < 1e-2
    assert (chosen & mask_a).sum() / mask_a.sum() > 0.95
    assert (chosen & ~mask_a).sum() < 0.02 * mask_a.sum()


def test_clicked_point_picks_the_cluster_under_it() -> None:
    points, mask_a, mask_b = scene()
    result = segment_selection(points, point=np.array([0.15, 0.0, 0.05]), search_radius_m=0.25)
    chosen = np.zeros(len(points), bool)
    chosen[result.indices] = True
    assert result.clusters >= 2
    assert (chosen & mask_b).sum() / mask_b.sum() > 0.95 and not (chosen & mask_a).any()


def test_template_from_selection_is_centred() -> None:
    points, mask_a, _ = scene()
    template, world_from_object = template_from_selection(
        "cube", points, box=Box.from_min_max([-0.06, -0.06, -0.01], [0.06, 0.06, 0.1]), material="wood"
    )
    assert np.allclose(np.asarray(template.points).mean(axis=0), 0, atol=1e-5)
    assert np.allclose(world_from_object[:2, 3], 0, atol=3e-3)
    assert template.material == "wood"


def test_empty_selections_are_refused() -> None:
    points, _, _ = scene()
    with pytest.raises(EmptySelectionError):
        segment_selection(points, box=Box.from_min_max([1, 1, 1], [1.1, 1.1, 1.1]))
    with pytest.raises(EmptySelectionError, match="plane"):  # only table inside
        segment_selection(points, box=Box.from_min_max([-0.3, 0.2, -0.01], [-0.2, 0.28, 0.01]))
    with pytest.raises(EmptySelectionError):
        Box.from_min_max([0, 0, 0], [0, 1, 1])
