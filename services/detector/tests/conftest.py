"""Shared geometry of the detector's tests."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest


def _box_surface(size: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals on a box's faces (centred on the origin), ``step`` apart."""
    points, normals = [], []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        gu = np.arange(-size[u] / 2, size[u] / 2 + 1e-9, step)
        gv = np.arange(-size[v] / 2, size[v] / 2 + 1e-9, step)
        uu, vv = np.meshgrid(gu, gv, indexing="ij")
        for sign in (-1.0, 1.0):
            p = np.zeros((uu.size, 3))
            p[:, u], p[:, v], p[:, axis] = uu.ravel(), vv.ravel(), sign * size[axis] / 2
            n = np.zeros_like(p)
            n[:, axis] = sign
            points.append(p)
            normals.append(n)
    return np.vstack(points), np.vstack(normals)


@pytest.fixture
def box_surface() -> Callable[[np.ndarray, float], tuple[np.ndarray, np.ndarray]]:
    """``box_surface(size, step)``: points and outward normals on a centred box's faces."""
    return _box_surface
