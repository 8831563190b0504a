"""The LM coloured ICP: grey scale, gradients, normals, and known motions on real frames."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from telepick.datasets import load_frame
from telepick.fusion.cloud import Cloud, intensity
from telepick.fusion.config import RegistrationConfig
from telepick.fusion.normals import smallest_eigenvectors
from telepick.fusion.preprocess import points_from_rgbd
from telepick.fusion.register import colour_gradients, get_registration, se3_exp
from telepick.transforms import rotation_angle_deg


def cloud_of(dataset, index: int) -> Cloud:
    return points_from_rgbd(load_frame(dataset, index), depth_min_m=0.1, depth_max_m=3.0)


def truth(dataset, i: int, j: int) -> np.ndarray:
    """camera_i_from_camera_j from the data set's ground truth."""
    gt = dataset.groundtruth
    return np.linalg.inv(gt[dataset.frames[i].timestamp]) @ gt[dataset.frames[j].timestamp]


def errors(estimate: np.ndarray, expected: np.ndarray) -> tuple[float, float]:
    e = np.linalg.inv(expected) @ estimate
    return float(np.linalg.norm(e[:3, 3])), rotation_angle_deg(e)


def test_grey_scale_is_the_bt601_luma() -> None:
    colours = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 200, 30]], dtype=np.uint8)
    expected = (0.299 * colours[:, 0] + 0.587 * colours[:, 1] + 0.114 * colours[:, 2]) / 255.0
    np.testing.assert_allclose(intensity(colours), expected, rtol=1e-12)
    np.testing.assert_allclose(intensity(colours)[:3], [0.299, 0.587, 0.114])
    assert intensity(np.full((1, 3), 255, np.uint8))[0] == pytest.approx(1.0)


def test_closed_form_normals_match_eigh() -> None:
    rng = np.random.default_rng(1)
    a = rng.normal(size=(500, 3, 5))
    m = a @ a.transpose(0, 2, 1)
    ours = smallest_eigenvectors(m)
    _, vectors = np.linalg.eigh(m)
    reference = vectors[:, :, 0]
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", ours, reference)), 1.0, atol=1e-6)


def test_colour_gradient_of_a_ramp_on_a_plane() -> None:
    from scipy.spatial import cKDTree

    from telepick.fusion.normals import neighbours

    rng = np.random.default_rng(2)
    xy = rng.uniform(-0.2, 0.2, size=(3000, 2))
    points = np.column_stack([xy, np.zeros(len(xy))])
    values = 0.5 + 2.0 * xy[:, 0] - 1.0 * xy[:, 1]  # d = (2, -1, 0) per metre
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    index = neighbours(cKDTree(points), points, k=10, radius_m=0.05)
    gradients = colour_gradients(points, normals, values, index)
    np.testing.assert_allclose(np.median(gradients, axis=0), [2.0, -1.0, 0.0], atol=1e-6)


@pytest.mark.parametrize(
    ("xi", "textureless"),
    [
        (np.array([0.02, -0.03, 0.01, 0.03, -0.02, 0.01]), False),
        (np.array([-0.01, 0.02, 0.03, -0.04, 0.01, 0.02]), True),
    ],
)
def test_recovers_a_known_motion_of_a_real_frame(kitchen, xi: np.ndarray, textureless: bool) -> None:
    """A real frame moved by ~2 degrees and ~4 cm is put back (texture-less: geometry alone)."""
    target = cloud_of(kitchen, 0)
    if textureless:
        target = Cloud(target.points, np.full_like(target.colours, 140), None, target.viewpoint)
    target_from_source = se3_exp(xi)
    source = target.transformed(np.linalg.inv(target_from_source))
    result = get_registration(RegistrationConfig()).register(source, target)
    t_err, r_err = errors(result.target_from_source, target_from_source)
    assert t_err < 2e-3 and r_err < 0.1, (t_err, r_err, result)
    assert result.path == ("geometric:textureless" if textureless else "coloured")
    assert result.fitness > 0.9 and result.inlier_rmse_m < 0.01
    assert result.iterations > 0 and np.isfinite(result.condition_number) and result.condition_number >= 1


@pytest.mark.parametrize(("i", "j", "t_tol", "r_tol"), [(0, 6, 0.01, 0.5), (30, 36, 0.01, 0.5)])
def test_recovers_ground_truth_motion_between_kitchen_frames(kitchen, i, j, t_tol, r_tol) -> None:
    result = get_registration(RegistrationConfig()).register(cloud_of(kitchen, j), cloud_of(kitchen, i))
    t_err, r_err = errors(result.target_from_source, truth(kitchen, i, j))
    assert t_err < t_tol and r_err < r_tol, (t_err, r_err)


def test_recovers_ground_truth_motion_of_the_living_room(livingroom) -> None:
    """Synthetic depth: frame 4 onto frame 0 (5 cm apart) within a millimetre."""
    result = get_registration(RegistrationConfig()).register(cloud_of(livingroom, 4), cloud_of(livingroom, 0))
    t_err, r_err = errors(result.target_from_source, truth(livingroom, 0, 4))
    assert t_err < 1e-3 and r_err < 0.05, (t_err, r_err)


def test_fixed_sigma_and_geometry_only_also_converge(livingroom) -> None:
    expected = truth(livingroom, 0, 2)
    source, target = cloud_of(livingroom, 2), cloud_of(livingroom, 0)
    for config in (RegistrationConfig(adaptive_sigma=False), RegistrationConfig(sigma=1.0)):
        result = get_registration(config).register(source, target)
        t_err, r_err = errors(result.target_from_source, expected)
        assert t_err < 2e-3 and r_err < 0.1, (config, t_err, r_err)
    assert get_registration(RegistrationConfig(sigma=1.0)).register(source, target).path == "geometric"


def test_rejects_a_bad_schedule() -> None:
    with pytest.raises(ValueError):
        RegistrationConfig(voxel_sizes_m=[0.04, 0.02], max_iterations=[10])


def test_constrained_basis_leaves_out_a_free_translation() -> None:
    from telepick.fusion.register import _constrained_basis

    # A floor (normal z) and a wall (normal y): sliding along x is free.
    rng = np.random.default_rng(3)
    floor = np.column_stack([rng.uniform(-0.5, 0.5, 2000), rng.uniform(0.0, 0.5, 2000), np.zeros(2000)])
    wall = np.column_stack([rng.uniform(-0.5, 0.5, 2000), np.zeros(2000), rng.uniform(0.0, 0.5, 2000)])
    points = np.vstack([floor, wall])
    normals = np.vstack([np.tile([0.0, 0.0, 1.0], (2000, 1)), np.tile([0.0, 1.0, 0.0], (2000, 1))])
    jac = np.column_stack([np.cross(points, normals), normals])
    h = jac.T @ jac
    basis = _constrained_basis(h, 0.4, 0.005)
    assert basis is not None and basis.shape == (6, 5)
    free = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    np.testing.assert_allclose(basis.T @ free, 0.0, atol=1e-9)  # no step can slide along x
    assert _constrained_basis(h, 0.4, 0.0) is None


def test_a_crease_does_not_slide_away() -> None:
    """Two planes meeting in a line, moved along it: geometry says nothing about that motion,
    so the registration stays at its start along the line instead of sliding off."""
    rng = np.random.default_rng(4)
    n = 6000
    floor = np.column_stack([rng.uniform(-0.4, 0.4, n), rng.uniform(0.0, 0.4, n), np.full(n, 0.6)])
    wall = np.column_stack([rng.uniform(-0.4, 0.4, n), np.zeros(n), rng.uniform(0.2, 0.6, n)])
    target = Cloud(np.vstack([floor, wall]) + rng.normal(0, 1e-3, (2 * n, 3)), None, None, np.zeros(3))
    target_from_source = se3_exp(np.array([0.0, 0.0, 0.0, 0.03, 0.004, -0.003]))
    source = target.transformed(np.linalg.inv(target_from_source))
    result = get_registration(RegistrationConfig(degeneracy_ratio=0.005)).register(source, target)
    error = np.linalg.inv(target_from_source) @ result.target_from_source
    assert abs(error[1, 3]) < 2e-3 and abs(error[2, 3]) < 2e-3, error  # the constrained axes: recovered
    assert abs(error[0, 3]) <= 0.03 + 2e-3, error  # along the crease: no farther than the start was


def test_adaptive_normals_keep_a_table_flat_next_to_a_box() -> None:
    """Next to an edge a wide fit tilts a table's normal towards the box's side; the adaptive
    choice keeps the narrow fit there and the wide one on the open, noisy table."""
    from scipy.spatial import cKDTree

    from telepick.fusion.normals import adaptive_normals, neighbours, normals_and_variation

    rng = np.random.default_rng(5)
    step = 0.005
    gx, gy = np.meshgrid(np.arange(-0.2, 0.2, step), np.arange(-0.2, 0.2, step))
    table = np.column_stack([gx.ravel(), gy.ravel(), rng.normal(0.0, 3e-4, gx.size)])
    table = table[table[:, 0] < 0.05]
    gy2, gz = np.meshgrid(np.arange(-0.2, 0.2, step), np.arange(step, 0.1, step))
    side = np.column_stack([np.full(gy2.size, 0.05), gy2.ravel(), gz.ravel()])  # the box's side, x = 5 cm
    points = np.vstack([table, side])
    tree = cKDTree(points)
    narrow_index = neighbours(tree, points, k=10, radius_m=0.01)
    wide_index = neighbours(tree, points, k=120, radius_m=0.04)
    narrow, wide = normals_and_variation(points, narrow_index), normals_and_variation(points, wide_index)
    normals = adaptive_normals(narrow, wide, points, viewpoint=np.array([0.0, 0.0, 1.0]))
    tilt = lambda n: np.degrees(np.arccos(np.clip(np.abs(n[:, 2]), 0.0, 1.0)))  # noqa: E731
    near = np.flatnonzero((table[:, 0] > 0.03) & (table[:, 0] < 0.045) & (np.abs(table[:, 1]) < 0.15))
    open_table = np.flatnonzero((table[:, 0] < -0.05) & (np.abs(table[:, 1]) < 0.15))
    assert np.median(tilt(wide[0][near])) > 5.0  # the wide fit alone leans towards the side
    assert np.median(tilt(normals[near])) < 2.0
    # On the open table the wide fit is the less noisy one, and it is the one kept.
    assert np.mean(tilt(normals[open_table])) < 0.8 * np.mean(tilt(narrow[0][open_table]))
    assert np.all(normals[:, 2][: len(table)] > 0)  # oriented towards the viewpoint


def test_the_finest_scale_has_its_own_correspondence_distance() -> None:
    icp = get_registration(RegistrationConfig(voxel_sizes_m=[0.04, 0.02, 0.01], max_iterations=[5, 5, 5]))
    assert icp.max_distance(0.04) == pytest.approx(0.06)
    assert icp.max_distance(0.01) == pytest.approx(0.01)
    same = get_registration(RegistrationConfig(finest_correspondence_factor=None))
    assert same.max_distance(min(s.voxel_m for s in same.scales)) == pytest.approx(1.5 * 0.01)


def test_a_textureless_target_skips_its_gradients_and_a_textured_one_gets_them_all() -> None:
    from telepick.fusion.register import prepare_target

    rng = np.random.default_rng(6)
    xy = rng.uniform(-0.3, 0.3, size=(40000, 2))
    points = np.column_stack([xy, np.full(len(xy), 0.8)])
    plain = Cloud(points, np.full((len(points), 3), 128, np.uint8), None, np.zeros(3))
    stripes = ((np.sin(xy[:, 0] * 60.0) > 0) * 200 + 20).astype(np.uint8)
    textured = Cloud(points, np.repeat(stripes[:, None], 3, axis=1), None, np.zeros(3))
    flat = prepare_target(plain, voxel_m=0.01, texture_sample=500)
    assert not flat.colour_informative and not flat.gradients.any()
    sampled = prepare_target(textured, voxel_m=0.01, texture_sample=500)
    full = prepare_target(textured, voxel_m=0.01, texture_sample=None)
    assert sampled.colour_informative and full.colour_informative
    np.testing.assert_allclose(sampled.gradients, full.gradients)  # every point's, not the sample's


def test_the_release_lets_the_rotation_settle_after_a_held_slide() -> None:
    """A crease with a low bump: the bump pins the slide only weakly, so the hold keeps the
    start along it and the rotation bends to make up for it; the unheld steps at the finest
    scale straighten the rotation without giving up the hold's translation."""
    rng = np.random.default_rng(7)
    n = 8000
    floor = np.column_stack([rng.uniform(-0.4, 0.4, n), rng.uniform(0.0, 0.4, n), np.full(n, 0.6)])
    wall = np.column_stack([rng.uniform(-0.4, 0.4, n), np.zeros(n), rng.uniform(0.2, 0.6, n)])
    x, y = rng.uniform(-0.1, 0.1, 3000), rng.uniform(0.05, 0.25, 3000)
    bump = np.column_stack([x, y, 0.6 - 0.01 * np.exp(-(x**2 + (y - 0.15) ** 2) / 0.003)])
    target = Cloud(np.vstack([floor, wall, bump]) + rng.normal(0, 5e-4, (2 * n + 3000, 3)), None, None, np.zeros(3))
    target_from_source = se3_exp(np.array([0.0, 0.0, 0.02, 0.01, 0.004, -0.003]))
    source = target.transformed(np.linalg.inv(target_from_source))
    held, released = (
        get_registration(RegistrationConfig(release_iterations=k)).register(source, target) for k in (0, 5)
    )
    r_held = errors(held.target_from_source, target_from_source)[1]
    t_released, r_released = errors(released.target_from_source, target_from_source)
    assert r_released <= r_held + 1e-6, (r_held, r_released)
    assert t_released < 0.015 and r_released < 0.5, (t_released, r_released)


def test_a_flat_texture_less_view_turns_by_its_few_colour_edges() -> None:
    """A grey table with three dark tiles seen from above: the geometry leaves the turn about the
    normal and the slide free, and most points have no texture (the target is texture-less), so
    the geometric fit keeps the start there; its degenerate normal equations send it to the
    colour term, whose few edges find the motion."""
    rng = np.random.default_rng(3)
    g = np.arange(-0.3, 0.3, 0.004)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    grey = np.full(xx.size, 150, np.uint8)
    for cx, cy in ((-0.15, -0.1), (0.12, 0.05), (-0.02, 0.18)):
        grey[(np.abs(xx.ravel() - cx) < 0.05) & (np.abs(yy.ravel() - cy) < 0.04)] = 40
    colours = np.repeat(grey[:, None], 3, axis=1)

    def view() -> Cloud:  # the table at 0.8 m with 1 mm of depth noise
        depth = 0.8 + rng.normal(0.0, 1e-3, xx.size)
        return Cloud(np.column_stack([xx.ravel(), yy.ravel(), depth]), colours, None, np.zeros(3))

    target_from_source = se3_exp(np.array([0.0, 0.0, np.radians(2.0), 0.008, -0.005, 0.0]))
    target, source = view(), view().transformed(np.linalg.inv(target_from_source))
    rescued = get_registration(RegistrationConfig()).register(source, target)
    geometric = get_registration(RegistrationConfig(degenerate_condition=0)).register(source, target)
    assert geometric.path == "geometric:textureless" and geometric.condition_number > 1e4
    assert rescued.path == "geometric:textureless>coloured:degenerate"
    t_geometric, r_geometric = errors(geometric.target_from_source, target_from_source)
    t_rescued, r_rescued = errors(rescued.target_from_source, target_from_source)
    assert r_geometric > 1.5 and t_geometric > 5e-3  # the free directions stayed at the start
    assert r_rescued < 0.3 and t_rescued < 3e-3, (t_rescued, r_rescued)


def test_a_target_with_normals_fits_only_the_neighbours_it_reads() -> None:
    """Normals given (a coarse pyramid level, a model): the texture test's neighbours are the
    sample's alone, and a textured target still gets every point's gradients as a full fit would."""
    from telepick.fusion.normals import neighbours
    from telepick.fusion.register import prepare_target
    from telepick.fusion.voxelize import voxel_down_sample

    rng = np.random.default_rng(10)
    xy = rng.uniform(-0.3, 0.3, size=(40000, 2))
    points = np.column_stack([xy, 0.8 + 0.02 * np.sin(xy[:, 1] * 10.0)])
    normals = np.tile([0.0, 0.0, -1.0], (len(points), 1))
    stripes = ((np.sin(xy[:, 0] * 60.0) > 0) * 200 + 20).astype(np.uint8)
    cloud = Cloud(points, np.repeat(stripes[:, None], 3, axis=1), normals, np.zeros(3))
    target = prepare_target(cloud, voxel_m=0.01, knn=10, texture_sample=500)
    down = voxel_down_sample(cloud, 0.01)
    tree = cKDTree(down.points)
    index = neighbours(tree, down.points, k=10, radius_m=0.02)
    full = colour_gradients(down.points, down.normals, down.intensity(), index)
    assert target.colour_informative
    np.testing.assert_allclose(target.gradients, full)
    rows = np.arange(0, len(down), 7)
    np.testing.assert_allclose(
        colour_gradients(down.points, down.normals, down.intensity(), index[rows], rows=rows),
        full[rows],
    )
