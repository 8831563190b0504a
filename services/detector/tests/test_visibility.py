"""Single views judged by what the sensor could see: its position from the normals, and the
visible / seen-through evidence of a pose (against the twin's truth)."""

from __future__ import annotations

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
