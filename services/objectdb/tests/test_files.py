"""Reading templates from mesh files: the sampled surface is the mesh's outer surface."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from telepick.objectdb.files import load_model, outer_surface, sample_surface
from telepick.robot.world import box_mesh


def _write_obj(path: Path, vertices: np.ndarray, triangles: np.ndarray) -> Path:
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in triangles]
    path.write_text("\n".join(lines) + "\n")
    return path


def _outward(points: np.ndarray, normals: np.ndarray, centre: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", points - centre, normals) > 0


def test_faces_buried_inside_overlapping_bodies_are_not_template_surface(tmp_path: Path) -> None:
    """Two 6 cm boxes that overlap by half, in one mesh with no boolean union (as overlapping
    CAD bodies export): the samples on each box's faces inside the other are dropped, the rest
    are kept with their normals."""
    vertices, triangles = box_mesh((0.06, 0.06, 0.06))
    two = np.vstack([vertices, vertices + [0.03, 0.0, 0.0]]), np.vstack([triangles, triangles + 8])
    both = _write_obj(tmp_path / "both.obj", *two)
    model = load_model(both)

    def buried(points: np.ndarray) -> np.ndarray:  # on the faces at x = 0 and 0.03, off their rims
        on_face = (np.abs(points[:, 0]) < 1e-6) | (np.abs(points[:, 0] - 0.03) < 1e-6)
        return on_face & np.all(np.abs(points[:, 1:]) < 0.03 - 1e-4, axis=1)

    assert buried(sample_surface(*two, count=20000)[0]).mean() > 0.15  # the premise: 2 of 12 faces
    assert not buried(model.points).any()
    shell = np.abs(model.points[:, 0] - 0.015) > 0.045 - 1e-4  # the end faces at x = -0.03, 0.06
    assert np.count_nonzero(shell) > 0.1 * len(model.points)
    assert np.all(_outward(model.points, model.normals, np.array([0.015, 0.0, 0.0])))


def test_a_facet_wound_the_wrong_way_gets_its_normals_turned_out() -> None:
    """A box with its top face's two triangles wound inwards: their samples' normals are
    turned to point out; the other faces' are left as they are."""
    vertices, triangles = box_mesh((0.08, 0.05, 0.04))
    flipped = triangles.copy()
    flipped[-2:] = flipped[-2:, [0, 2, 1]]  # the +z face
    points, normals, _ = sample_surface(vertices, flipped, count=4000)
    assert not np.all(_outward(points, normals, np.zeros(3)))  # the premise: some point in
    kept, turned = outer_surface(vertices, flipped, points, normals)
    assert kept.all()
    assert np.all(_outward(points, turned, np.zeros(3)))
    unchanged = np.abs(points[:, 2]) < 0.02 - 1e-6
    assert np.array_equal(turned[unchanged], normals[unchanged])


def test_an_open_sheet_is_kept_as_it_is() -> None:
    """A single square (free space on both sides): nothing dropped, nothing turned."""
    vertices = np.array([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0]], dtype=float)
    triangles = np.array([[0, 1, 2], [0, 2, 3]])
    points, normals, _ = sample_surface(vertices, triangles, count=500)
    kept, turned = outer_surface(vertices, triangles, points, normals)
    assert kept.all() and np.array_equal(turned, normals)
