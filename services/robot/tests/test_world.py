"""The cell: objects placed by seed, apart, resting stably on the table; released ones fall."""

from __future__ import annotations

import numpy as np
import pytest

from telepick.codec import decode, encode
from telepick.messages.robot_sim import World
from telepick.robot.world import CellWorld, _centre_of_mass, build_world, footprints_overlap


@pytest.fixture(scope="module")
def world() -> CellWorld:
    return build_world(seed=11, object_count=6)


def test_cell_dimensions(world: CellWorld) -> None:
    inner = [b for b in world.static_bodies if b.name in ("floor", "ceiling")]
    floor = world.body("floor").vertices_in_world()
    ceiling = world.body("ceiling").vertices_in_world()
    assert floor[:, 2].max() == pytest.approx(0.0)
    assert ceiling[:, 2].min() == pytest.approx(1.2)
    assert world.body("wall_x_max").vertices_in_world()[:, 0].min() == pytest.approx(0.9)
    assert world.body("wall_y_min").vertices_in_world()[:, 1].max() == pytest.approx(-0.65)
    assert len(inner) == 2
    # The UR5e hangs from the ceiling, its base z pointing down.
    np.testing.assert_allclose(world.world_from_base[:3, 3], [0, 0, 1.2])
    np.testing.assert_allclose(world.world_from_base[:3, 2], [0, 0, -1])


def test_objects_rest_stably_apart_on_the_table(world: CellWorld) -> None:
    objects = world.objects
    assert len(objects) == 6
    table_top = world.layout.table_height_m
    for body in objects:
        vertices = body.vertices_in_world()
        assert vertices[:, 2].min() == pytest.approx(table_top, abs=1e-6)
        # Centre of mass above the contact patch (the vertices touching the table).
        com = body.world_from_body[:3, :3] @ _centre_of_mass(body.vertices, body.triangles) + body.world_from_body[:3, 3]
        contact = vertices[vertices[:, 2] < table_top + 1e-4, :2]
        assert len(contact) >= 3
        assert contact[:, 0].min() < com[0] < contact[:, 0].max()
        assert contact[:, 1].min() < com[1] < contact[:, 1].max()
    for i, a in enumerate(objects):
        for b in objects[i + 1 :]:
            assert not footprints_overlap(a.footprint(), b.footprint(), world.layout.clearance_m * 0.99)


def test_placement_is_seeded() -> None:
    a, b, c = build_world(seed=5, object_count=4), build_world(seed=5, object_count=4), build_world(seed=6, object_count=4)
    np.testing.assert_array_equal(a.objects[0].world_from_body, b.objects[0].world_from_body)
    assert not np.allclose(a.objects[0].world_from_body, c.objects[0].world_from_body)


def test_footprint_overlap_test() -> None:
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    assert footprints_overlap(square, square + [0.5, 0.5])
    assert not footprints_overlap(square, square + [1.5, 0])
    assert footprints_overlap(square, square + [1.05, 0], clearance_m=0.1)


def test_a_released_object_falls_onto_the_table_and_settles(world: CellWorld) -> None:
    body = world.objects[0]
    original = body.world_from_body.copy()
    tilted = original.copy()
    angle = np.deg2rad(20)
    tilted[:3, :3] = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]]) @ original[:3, :3]
    tilted[:3, 3] += [0.02, 0.0, 0.25]
    body.world_from_body = tilted
    world.settle(body)
    vertices = body.vertices_in_world()
    assert vertices[:, 2].min() == pytest.approx(world.layout.table_height_m, abs=1e-3)
    # It lands upright again: the same rest face down as before.
    np.testing.assert_allclose(body.world_from_body[:3, 2] @ [0, 0, 1], original[:3, 2] @ [0, 0, 1], atol=1e-6)
    body.world_from_body = original


def test_world_message_round_trip(world: CellWorld) -> None:
    message = decode(encode(world.to_message(123)), World)
    rebuilt = CellWorld.from_message(message)
    assert [b.name for b in rebuilt.bodies] == [b.name for b in world.bodies]
    for a, b in zip(rebuilt.bodies, world.bodies, strict=True):
        np.testing.assert_allclose(a.vertices_in_world(), b.vertices_in_world())
