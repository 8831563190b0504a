"""Single views judged by what the sensor could see: its position from the normals, and the
visible / seen-through evidence of a pose (against the twin's truth)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def test_viewpoint_of_a_single_view_and_none_for_a_fused_scan() -> None:
    from telepick.detector.detector import Detector
    from telepick.detector.scenes import make_scene

    detector = Detector()
    view = make_scene(seed=3, objects=4, kind="view", elevation_deg=30.0, clutter=True)
    prepared = detector.prepare_scene(view.points, colours=view.colours, normals=view.normals)
    assert prepared.viewpoint is not None
    camera = view.cameras[0][:3, 3]
    assert np.linalg.norm(prepared.viewpoint - camera) < 0.05 * np.linalg.norm(camera - view.points.mean(axis=0))
    fused = make_scene(seed=1, objects=3, kind="fused", elevation_deg=50.0)
    assert detector.prepare_scene(fused.points, colours=fused.colours, normals=fused.normals).viewpoint is None


def test_occluded_part_is_judged_by_its_visible_side() -> None:
    """At its true pose an occluded part's visible model points are mostly supported and rarely
    seen through; turned upside down in place, the sensor sees past much of its surface."""
    from telepick.detector.detector import Detector, view_evidence
    from telepick.detector.scenes import make_scene
    from telepick.fusion.cloud import transform_points
    from telepick.objectdb.files import load_model
    from telepick.robot.assets import asset_path, object_catalogue

    scene = make_scene(seed=3, objects=4, kind="view", elevation_deg=30.0, clutter=True)
    detector = Detector()
    c = detector.config
    prepared = detector.prepare_scene(scene.points, colours=scene.colours, normals=scene.normals)
    catalogue = object_catalogue()
    checked = 0
    for obj in scene.objects:
        if obj.occlusion > 0.5:
            continue
        model = load_model(asset_path(catalogue[obj.name]))
        template = detector.prepare_template(obj.name, model.points, normals=model.normals, describe=False)
        instance = detector.verify_pose(prepared, template, obj.world_from_object)
        assert instance is not None, (obj.name, obj.occlusion)
        assert instance.seen > 0.5 and instance.through < c.max_see_through
        # The same part upside down about its centre: its hidden bottom faces the sensor now.
        flip = np.diag([1.0, -1.0, -1.0, 1.0])
        centre = template.reference
        flip[:3, 3] = centre - flip[:3, :3] @ centre
        pose = obj.world_from_object @ flip
        moved = transform_points(pose, template.points)
        visible, through = view_evidence(prepared, moved, template.normals @ pose[:3, :3].T, 2 * c.inlier_m, c.voxel_m)
        true_moved = transform_points(obj.world_from_object, template.points)
        true_visible, true_through = view_evidence(
            prepared, true_moved, template.normals @ obj.world_from_object[:3, :3].T, 2 * c.inlier_m, c.voxel_m
        )
        assert through.sum() / max(visible.sum(), 1) > true_through.sum() / max(true_visible.sum(), 1)
        checked += 1
    assert checked >= 2


def test_view_evidence_breaks_the_batched_icp_tie_of_a_pose_lifted_onto_its_bottom_face(box_surface) -> None:
    """A flat box seen from straight above shows only its top face: the box resting on the table
    and the box lifted by its height (its bottom face on those points) explain them equally
    well; what the sensor could see of the model ranks the resting one first."""
    from telepick.detector.clusters import batched_icp
    from telepick.detector.detector import Detector

    size = np.array([0.06, 0.05, 0.02])
    detector = Detector()
    c = detector.config
    # The view: the table (but where the box stands) and the box's top face, normals up.
    g = np.arange(-0.15, 0.15, 0.002)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    table = np.c_[xx.ravel(), yy.ravel(), np.zeros(xx.size)]
    table = table[~np.all(np.abs(table[:, :2]) <= size[:2] / 2 + 0.002, axis=1)]
    tu, tv = np.meshgrid(np.arange(-size[0] / 2, size[0] / 2 + 1e-9, 0.002), np.arange(-size[1] / 2, size[1] / 2 + 1e-9, 0.002))
    top = np.c_[tu.ravel(), tv.ravel(), np.full(tu.size, size[2])]
    points = np.vstack([table, top])
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    scene = detector.prepare_scene(points, normals=normals, viewpoint=np.array([0.0, 0.0, 0.6]))
    assert scene.viewpoint is not None and scene.plane is not None
    box, box_normals = box_surface(size, 0.002)
    template = detector.prepare_template("box", box, normals=box_normals, describe=False)
    resting, lifted = np.eye(4), np.eye(4)
    resting[2, 3], lifted[2, 3] = size[2] / 2, 1.5 * size[2]
    cluster = scene.points[scene.points[:, 2] > size[2] / 2]
    assert len(cluster) > 50
    hypotheses = np.stack([lifted, resting])  # the lifted one first: plain share keeps it there
    args = dict(thresholds=[0.005, 0.005], keep=[2, 2])
    plain, plain_share = batched_icp(hypotheses, cluster, template.tree, template.points, **args)
    assert abs(plain_share[0] - plain_share[1]) < c.cluster_share_gap  # a tie by share
    assert abs(plain[0][2, 3] - lifted[2, 3]) < 0.003
    view = detector._view_support(scene, template, hypotheses)
    assert view[1] > view[0] + 0.1
    ranked, _ = batched_icp(
        hypotheses, cluster, template.tree, template.points, **args,
        view=lambda poses: detector._view_support(scene, template, poses), view_from=0,
        view_gap=c.cluster_share_gap,
    )  # fmt: skip
    assert abs(ranked[0][2, 3] - resting[2, 3]) < 0.003


def test_a_part_the_stereo_saw_in_patches_is_accepted_at_its_true_pose() -> None:
    """The twin's view 6: its stereo matched 43 % of obj_09's visible surface (the rest is holes),
    so its true pose is verified (min_visible_fitness), while the pose turned upside down in place
    is refused (the sensor sees past it)."""
    from telepick.detector.bench import _templates, bench_scene
    from telepick.detector.detector import Detector

    scene = bench_scene("view", 6)
    [part] = [o for o in scene.objects if o.name == "tless_obj_09"]
    detector = Detector()
    prepared = detector.prepare_scene(scene.points, colours=scene.colours, normals=scene.normals)
    points, normals = _templates([part.name])[part.name]
    template = detector.prepare_template(part.name, points, normals=normals)
    found = detector.verify_pose(prepared, template, part.world_from_object)
    assert found is not None and 0.4 <= found.seen < 0.45, found and found.seen
    flipped = part.world_from_object @ np.diag([1.0, -1.0, -1.0, 1.0])  # half a turn about its x axis
    assert detector.verify_pose(prepared, template, flipped) is None


def test_a_thin_part_and_a_far_one_pass_the_lenient_view_test_at_their_true_poses(mssd_of_found: Callable) -> None:
    """A made-up tee (6 cm, a thin plate) and obj_23 a metre from the sensor: their scene
    normals are too noisy to agree with the models' and the stereo leaves their outlines without
    depth, which refused the tee's fits on its cluster (seen 0.33, seen through 0.15: an
    outline a pixel off). The lenient test (met along the rays, a pixel's margin at the
    outline) verifies both true poses but not the tee moved by 15 % of its size, and both
    parts are detected on their clusters."""
    import tempfile

    from telepick.detector.bench import UNSEEN_SEED, _templates, bench_scene, write_parts
    from telepick.detector.config import DetectionConfig, part_diameter
    from telepick.detector.detector import Detector
    from telepick.detector.scenes import unseen_parts
    from telepick.objectdb.files import load_model
    from telepick.robot.assets import asset_path, object_catalogue, read_mesh

    parts = unseen_parts(UNSEEN_SEED + 2)
    with tempfile.TemporaryDirectory() as folder:
        models = {name: load_model(file) for name, file in write_parts(parts, folder).items()}
    detector = Detector(DetectionConfig().for_parts(part_diameter(m.points) for m in models.values()))
    scene = bench_scene("view", 2, meshes=parts)
    prepared = detector.prepare_scene(scene.points, colours=scene.colours)  # as from a file: no normals
    [tee] = [o for o in scene.objects if o.name.endswith("_tee")]
    model = models[tee.name]
    template = detector.prepare_template(tee.name, model.points, normals=model.normals)
    found = detector.verify_pose(prepared, template, tee.world_from_object, lenient=True)
    assert found is not None and found.through < 0.05, found and found.through
    for axis in (0, 1):
        moved = tee.world_from_object.copy()
        moved[axis, 3] += 0.15 * template.diameter_m
        assert detector.verify_pose(prepared, template, moved, lenient=True) is None, axis
    vertices, triangles = parts[tee.name]
    errors = mssd_of_found(detector.detect(prepared, [template]), tee.world_from_object, vertices, triangles)
    assert min(errors) < 0.1 * part_diameter(vertices), errors

    scene = bench_scene("view", 4)
    [far] = [o for o in scene.objects if o.name == "tless_obj_23"]
    assert np.linalg.norm(far.world_from_object[:3, 3] - scene.cameras[0][:3, 3]) > 1.0
    shipped = _templates(sorted({o.name for o in scene.objects}))
    detector = Detector(DetectionConfig().for_parts(part_diameter(p) for p, _ in shipped.values()))
    prepared = detector.prepare_scene(scene.points, colours=scene.colours, normals=scene.normals)
    points, normals = shipped[far.name]
    template = detector.prepare_template(far.name, points, normals=normals)
    found = detector.verify_pose(prepared, template, far.world_from_object, lenient=True)
    assert found is not None and found.through < detector.config.max_see_through, found and found.through
    # Its true fit pairs only 89 % of its cluster at the batched ICP's last 5 mm (the noise is
    # 3 mm there): the lenient test is tried below 90 % too, and finds it.
    vertices, triangles = read_mesh(asset_path(object_catalogue()[far.name]))
    errors = mssd_of_found(detector.detect(prepared, [template]), far.world_from_object, vertices, triangles)
    assert errors and min(errors) < 0.1 * part_diameter(vertices), errors
