"""The cluster hypothesis generator, and full detection on a fused twin scan."""

from __future__ import annotations

import numpy as np

from telepick.detector.clusters import axis_rotations, euclidean_clusters


def test_axis_rotations_are_the_24_proper_ones() -> None:
    r = axis_rotations()
    assert r.shape == (24, 3, 3)
    assert np.allclose(np.linalg.det(r), 1.0)
    assert len({tuple(m.ravel()) for m in r}) == 24


def test_euclidean_clusters_separate_blobs_and_drop_noise() -> None:
    rng = np.random.default_rng(0)
    blobs = [rng.normal(centre, 0.01, (200, 3)) for centre in ([0, 0, 0], [0.2, 0, 0], [0, 0.3, 0])]
    noise = np.array([[1.0, 1.0, 1.0]])
    labels = euclidean_clusters(np.vstack(blobs + [noise]), 0.02, 10)
    assert labels[-1] == -1
    assert len(set(labels[:-1])) == 3
    assert all(len(set(labels[i * 200 : (i + 1) * 200])) == 1 for i in range(3))
