"""Settings of the detector (every default lives here; env: ``TELEPICK_DETECTOR_*``).

Defaults are the paper's where it gives them (colour SHOT, squared descriptor distance < 0.45)
and otherwise tuned on the twin's T-LESS parts (7-15 cm across) seen by its noisy stereo
sensor: a 4 mm working voxel (finer for a request of parts under 7 cm), supports and Hough
bins relative to each template's diameter.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from telepick.config import ServiceSettings

__all__ = ["DetectionConfig", "DetectorSettings", "ScaleOutConfig", "part_diameter"]


def part_diameter(points: np.ndarray) -> float:
    """A template's size for :meth:`DetectionConfig.for_parts`: its points' box diagonal."""
    points = np.asarray(points, dtype=np.float64)
    return float(np.linalg.norm(np.ptp(points, axis=0))) if len(points) else np.inf


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DetectionConfig(_Section):
    """Every parameter of the detection pipeline, in metres where it is a length.

    ``*_factor`` lengths are relative to the template's diameter, so one setting suits parts
    of any size (each template gets its own radii, rounded to ``radius_step_m``).
    """

    voxel_m: float = Field(
        default=0.004, gt=0,
        description="Working resolution of scene and templates (at most: see part_voxels)",
    )
    part_voxels: float = Field(
        default=18.0, ge=0,
        description="A request's smallest template spans about this many working voxels or more (finer down to "
        "min_voxel_m: a 5 cm part at 4 mm is a dozen voxels across, too few to tell its turns apart; 0: voxel_m always)",
    )
    min_voxel_m: float = Field(
        default=0.003, gt=0,
        description="The finest working voxel part_voxels sets (at 2.5 mm the view test saw through true poses of small parts)",
    )
    voxel_step_m: float = Field(default=0.0005, gt=0, description="part_voxels' voxels are multiples of this")
    blas_threads: int = Field(
        default=1, ge=0,
        description="BLAS threads while detecting (0: as they are): its products are small, threads only wait",
    )
    workers: int = Field(
        default=2, ge=1,
        description="Threads one detection runs its templates on (same result as 1; one instance per core: set 1), "
        "and the most its k-d tree queries and ray casts take: an instance set to 1 stays on one core",
    )
    open3d_threads: int = Field(
        default=1, ge=0,
        description="Open3D's threads in its ICP (0: as they are); 1 makes its poses the same every run",
    )
    normal_radius_m: float = Field(default=0.012, gt=0)
    normal_knn: int = Field(default=16, ge=3)
    workspace_min_m: list[float] | None = Field(
        default=None, min_length=3, max_length=3,
        description="Scene points outside this box (with workspace_max_m) are dropped first (None: no box)",
    )
    workspace_max_m: list[float] | None = Field(default=None, min_length=3, max_length=3)
    remove_plane: bool = Field(default=True, description="Drop the scene's largest plane (the table) first")
    plane_distance_m: float = Field(default=0.005, gt=0, description="Plane inlier distance")
    support_band_sigmas: float = Field(
        default=5.0, ge=0,
        description="Points within this many sigmas of the support's noise above it go with it (plane_distance_m at "
        "most; sigma: robust, of its points below it, where no part is): the twin's stereo noise, 1.0-4.2 mm on the "
        "working voxels, fills the whole band; under 0.5 mm of noise a part 3 mm thick lying flat stays (0: "
        "plane_distance_m always)",
    )
    min_support_band_m: float = Field(
        default=0.001, ge=0,
        description="The support's band is never thinner (a plate sampled on both faces averages to its middle in "
        "the working voxels: 3 mm thick, 1.5 mm up)",
    )
    min_plane_fraction: float = Field(default=0.2, ge=0, le=1, description="Smaller planes are kept")
    support_min_over: float = Field(
        default=0.8, ge=0, le=1,
        description="The first plane is a support only when this share of what stands beyond its band lies over "
        "the outline of its points (each scene on a table here: 1.0; a part's face in a scene with no table: "
        "0.1-0.7) ...",
    )
    support_max_below: float = Field(
        default=0.05, ge=0,
        description="... and what lies beyond the band on its other side, over that outline, is at most this "
        "ratio of what stands on it (on a table: 0; faces that line up across floating parts: 0.06-4); "
        "else no plane is removed",
    )
    support_layer: float = Field(
        default=0.1, ge=0,
        description="A layer parallel to the first plane beyond its band, covering this share of its area or more, "
        "is no part (a table's underside in a mesh sampled all round: 1.0; the floor seen past a table's edge: "
        "0.17-0.37; parts' top faces: 0.03): it is not counted in finding the side the parts stand on, and it "
        "is the support when it fills its outline (support_fill) and the parts stand over it",
    )
    support_layer_min_m2: float = Field(
        default=0.04, ge=0,
        description="... and this area or more (a part's face, parallel to another's in a scene with no table, is "
        "no such layer)",
    )
    support_fill: float = Field(
        default=0.6, ge=0,
        description="The first plane is a support only when its points cover this share of its outline (cells of "
        "support_fill_cell_m; the twin's tables 0.90-1.0), and a layer beyond its band is solid when it does (a "
        "table's underside): parts' faces in line across a scene with no table cover 0.27-0.48",
    )
    support_fill_cell_m: float = Field(default=0.01, gt=0, description="Cell size of how much a plane covers its outline")
    support_edge_m: float = Field(
        default=0.008, ge=0,
        description="... counting only what lies this far in from the outline's edge: a table's sides, seen past "
        "its rim, hang below it within 2 mm of it in a view, and up to 6 mm in a fused scan seen from all round "
        "(its noisy top reaches past the edge; parts under a floating face: 6-40 mm in)",
    )
    support_retries: int = Field(
        default=1, ge=0,
        description="A first plane that is no support (a floor seen past a small table, seen in part, holds most "
        "points) is passed over for the next largest plane among the rest this many times",
    )
    plane_sample: int = Field(default=8000, ge=0, description="Plane candidates scored on this many points (0: all)")
    max_planes: int = Field(default=3, ge=1, description="Support planes removed (later ones parallel to the first)")
    later_plane_fraction: float = Field(default=0.02, ge=0, le=1, description="Of the scene, for planes after the first")
    later_plane_footprint: float = Field(
        default=0.25, ge=0, le=1,
        description="A plane after the first covers at least this share of the first's area (cells of "
        "plane_cell_m): a layer of the support spreads over it (0.37-0.98 in the twin's scenes), parts' top faces "
        "that happen to line up do not (0.01-0.10)",
    )
    later_plane_face: float = Field(
        default=0.25, ge=0,
        description="A cell of a plane after the first holding this share of the working points it could hold (of "
        "plane_cell_m / voxel_m squared) is a part's face in the support's noisy band, and stays: the band's noise "
        "fills 1-2 of 25, a flat part 10-36 (unless most cells are that full: a drifted copy of the support) ...",
    )
    later_plane_contrast: float = Field(
        default=3.0, ge=1,
        description="... and this x the layer's median cell (a fused scan's noise tail fills 3-6 of 25) ...",
    )
    later_plane_part: float = Field(
        default=0.05, ge=0, le=1,
        description="... in a patch of such cells covering at most this share of the first plane's area (a larger "
        "one is a piece of a drifted copy of the support)",
    )
    plane_cell_m: float = Field(default=0.02, gt=0, description="Cell size of a plane's covered area")
    thin_parts: bool = Field(
        default=True,
        description="Parts thinner than the support's band (a 3.5 mm plate under 1-1.5 mm of noise, whose band is "
        "5 mm) stay where they lie flat on it: patches of cells whose points lie clearly above it (thin_*)",
    )
    thin_cell_m: float = Field(default=0.01, gt=0, description="Cells of those patches")
    thin_raised_m: float = Field(default=0.002, ge=0, description="A cell's points' median height over the support, at least")
    thin_evidence: float = Field(
        default=4.0, ge=0, description="... and this many standard errors of that median (the twin's noise: none, at 2-3 mm)"
    )
    thin_min_points: int = Field(default=3, ge=1, description="Working points a cell holds, at least")
    thin_min_cells: int = Field(
        default=6, ge=1, description="Cells a patch holds, at least (at most: later_plane_part of the support's area)"
    )
    # Keypoints.
    harris_radius_m: float = Field(default=0.012, gt=0, description="Neighbourhood of the normals' covariance")
    harris_nms_radius_m: float = Field(default=0.01, gt=0, description="Non-maximum suppression radius")
    harris_threshold: float = Field(default=0.01, ge=0, description="On det(mean n n^T); a cube corner has 1/27")
    scene_spacing_m: float = Field(
        default=0.008, ge=0, description="Scene descriptors also on a uniform grid this fine (0: Harris-3D only)"
    )
    scene_spacing_factor: float = Field(
        default=0.26, ge=0,
        description="... thinned to this x a template's descriptor support where that is coarser (a large template's support spans many grid points)",
    )
    template_spacing_m: float = Field(
        default=0.0, ge=0, description="Template descriptors on a grid this fine (0: at every working point)"
    )
    template_spacing_factor: float = Field(
        default=0.13, ge=0,
        description="... or this x the descriptor support where that is coarser than the working voxel (a large part's descriptors as dense, in supports, as a 17 cm one's)",
    )
    # Descriptors.
    descriptor_radius_factor: float = Field(default=0.2, gt=0, description="SHOT support, x diameter")
    frame_radius_factor: float = Field(default=0.2, gt=0, description="Frame (LRF) support, x diameter")
    radius_step_m: float = Field(default=0.01, gt=0, description="Radii are rounded to this (shared scene work)")
    min_radius_m: float = Field(default=0.02, gt=0)
    descriptor_max_neighbours: int = Field(default=0, ge=0, description="0: all in the radius")
    support_spacing_factor: float = Field(
        default=0.13, ge=0,
        description="Supports sampled on a grid this x their radius where that is coarser than the working voxel (over 3 cm)",
    )
    facing_cos: float | None = Field(
        default=0.0, ge=-1, le=1, description="Supports leave out normals turned further from the keypoint's (None: keep all)"
    )
    azimuth_invariant: bool = Field(default=True, description="Descriptors independent of the frame's x axis")
    colour: bool = Field(default=True, description="Colour SHOT where template and scene have colours")
    # Correspondences.
    max_squared_distance: float = Field(default=0.45, gt=0, le=4, description="Correspondence threshold")
    match_k: int = Field(default=5, ge=1, description="Nearest template descriptors per scene descriptor")
    match_ratio: float = Field(default=0.5, ge=0, description="Kept within (1 + ratio) x the best squared distance")
    # Hough voting and poses.
    rotation_steps: int = Field(default=24, ge=1, description="Turns about the normal tried per correspondence")
    hough_bin_factor: float = Field(default=0.08, gt=0, description="Hough bin edge, x diameter")
    min_votes: int = Field(default=5, ge=1, description="Fewer correspondences in a peak are no instance")
    max_clusters: int = Field(default=6, ge=1, description="Hough peaks tried per template")
    max_hypotheses: int = Field(default=600, ge=1, description="Pose candidates per peak (sub-sampled)")
    max_checks: int = Field(default=400, ge=1, description="Correspondences a candidate is checked against")
    pose_inlier_factor: float = Field(default=0.1, gt=0, description="Correspondence agreement, x diameter")
    poses_per_cluster: int = Field(default=4, ge=1, description="Distinct consensus poses kept per peak")
    refine_per_cluster: int = Field(default=2, ge=1, description="Best-supported poses refined per peak")
    hough_refine_per_object: int = Field(
        default=0, ge=0,
        description="Coarse poses refined per scene cluster holding one object (best supported first; 0: none, the "
        "cluster generator's starts and refinement on that cluster cover it: as many found, a quarter less time)",
    )
    min_coarse_fitness: float = Field(default=0.08, ge=0, le=1, description="Unrefined support needed to refine")
    coarse_ratio: float = Field(default=0.6, ge=0, le=1, description="Refined only within this of the best support")
    # Refinement.
    crop_margin_m: float = Field(default=0.015, ge=0, description="The instance's box is enlarged by this for ICP")
    icp_voxels_m: list[float] = Field(default=[0.008, 0.004, 0.002], min_length=1, description="LM-ICP scales")
    icp_iterations: list[int] = Field(default=[10, 10, 10], min_length=1)
    refine_voxel_m: float = Field(default=0.002, gt=0, description="The scene kept for refinement")
    icp_max_points: int = Field(default=600, ge=20, description="Scene points LM-ICP uses per scale")
    # Verification.
    inlier_m: float = Field(default=0.004, gt=0, description="A model point is supported within this")
    normal_agreement: float = Field(default=0.7, ge=-1, le=1, description="Least cos between supporting normals")
    min_fitness: float = Field(default=0.15, ge=0, le=1, description="Least share of the model supported")
    min_inliers: int = Field(default=40, ge=1, description="Least supported model points")
    max_violation: float = Field(default=0.2, ge=0, le=1, description="Most scene points inside the model, per inlier")
    max_rmse_m: float = Field(default=0.003, gt=0, description="Most inlier RMSE after refinement")
    max_noise_factor: float = Field(
        default=2.0, ge=1,
        description="Verification widens inlier_m and max_rmse_m for a part farther from the sensor than most of "
        "the scene, by how the support plane's noise grows with range, up to this factor (1: never)",
    )
    max_sink_m: float = Field(
        default=0.005, ge=0,
        description="A posed part reaching further than this below the support plane is refused (the plane's inlier distance)",
    )
    support_extent: float = Field(
        default=2.0, gt=0,
        description="The plane supports a part (max_sink_m) when it covers (this x the part's diameter)^2 or more",
    )
    max_overlap: float = Field(
        default=0.3, ge=0, le=1, description="Most of an instance's support that may lie on a better one's surface"
    )
    overlap_cell_m: float = Field(
        default=0.006, gt=0, description="Shared support is counted in voxels this large"
    )
    max_instances: int = Field(default=10, ge=1, description="Most instances of one template")
    explained_m: float = Field(
        default=0.008, gt=0,
        description="Cluster points this far from the posed model explain nothing (soft: 1 - d / this)",
    )
    choice_coverage_power: float = Field(
        default=4.0, ge=0,
        description="Among a cluster's explanations, the share of its points each explains counts to this power",
    )
    choice_rmse_power: float = Field(
        default=2.0, ge=0,
        description="Among explanations of the same points, how tight each fit is (max_rmse_m / its RMSE) counts to this power (a near-symmetric twin fits a tenth of a mm or two worse)",
    )
    alternative_factor: float = Field(
        default=0.05, ge=0,
        description="Turns of a template that move 90% of it within this x diameter of itself are near-symmetries",
    )
    max_alternatives: int = Field(default=4, ge=0, description="Near-symmetric poses tried per kept instance")
    alternative_round_step_deg: float = Field(
        default=30.0, ge=0, lt=90,
        description="About an axis that all quarter turns pass as near-symmetries (a part round but for a small "
        "feature), the turns this far apart that pass too are tried after those, about the one kept (0: none)",
    )
    round_turn_evidence: float = Field(
        default=3.0, ge=0,
        description="Where no mesh is fitted along rays, a turn about the round axis replaces the one kept when the "
        "cluster's points at the refinement voxel lie closer to it by this many standard errors (paired)",
    )
    round_sweep_step_deg: float = Field(
        default=2.0, ge=0,
        description="... and the turns about it, every this many degrees, on which the cluster's points lie closest "
        "(unrefined: a turn about the round axis keeps the round surface where it is) are tried too "
        "(round_sweep_keep): a disc whose small features nearly repeat every 60 degrees (the data's cycloidal, "
        "sampled at 0.5 mm of noise, 12 seeds) was kept 58 or 123 degrees off twice and 8-18 degrees off 8 times, "
        "no 30-degree turn refined onto its truth; with the sweep all 12 within 0.6 degrees (0: none)",
    )
    round_sweep_points: int = Field(default=600, ge=10, description="Cluster points the sweep scores each turn on")
    round_sweep_keep: int = Field(default=5, ge=0, description="Best turns of the sweep refined and weighed")
    round_sweep_apart_deg: float = Field(default=10.0, ge=0, description="... this far apart, and from the kept turn")
    alternative_min_coverage: float = Field(
        default=0.8, ge=0, le=1, description="Only instances explaining this share of their cluster try them"
    )
    # Visibility (single views: the sensor's position given, or estimated from the normals).
    visibility: bool = Field(
        default=True, description="Judge poses by what the sensor could see of them (single views only)"
    )
    min_visible_fitness: float = Field(
        default=0.4, ge=0, le=1,
        description="Least share of the model points the sensor could see that are supported (the twin's stereo "
        "matched 43 % of a true part's visible surface in a plain view; the lenient test also counts those met along "
        "their rays)",
    )
    max_see_through: float = Field(
        default=0.12, ge=0, le=1, description="Most share of those where the sensor saw past the model's surface"
    )
    see_through_spread: float = Field(
        default=2.0, ge=1,
        description="The lenient view test (of a cluster that no fit passed) counts a point seen through only where every "
        "ray within this x the angle passes behind the model (the outline's pixels have no depth: a part 12 cm long, "
        "1 m off, refined from its truth looked 25 % seen through)",
    )
    min_seen_fitness: float = Field(
        default=0.04, ge=0, le=1, description="Least share of the whole model supported, with a view (min_fitness without)"
    )
    viewpoint_sample: int = Field(default=4000, ge=0, description="Points the viewpoint estimate uses (0: all)")
    # Cluster hypotheses (a second generator: one object per Euclidean cluster, see clusters.py).
    hough_hypotheses: bool = Field(default=True, description="The paper's generator (SHOT + Hough); off: clusters only")
    cluster_hypotheses: bool = Field(default=True, description="Also try poses per Euclidean cluster of the scene")
    cluster_radius_m: float = Field(default=0.012, gt=0, description="Points closer than this join a cluster")
    cluster_min_points: int = Field(default=40, ge=1, description="Smaller clusters (at the working voxel) are noise")
    cluster_extent_factor: float = Field(
        default=1.3, gt=0,
        description="Clusters larger than this x the template's span (the larger of its box diagonals in its own and "
        "in its principal axes) hold several objects",
    )
    cluster_merge_gap_m: float = Field(
        default=0.03, ge=0,
        description="Clusters this close are also tried as one object (a view cuts a concave part in two; 0: never)",
    )
    cluster_split_radius_m: float = Field(
        default=0.006, ge=0,
        description="A cluster's pieces at this radius are also tried as one object each (parts nearly touching; 0: never)",
    )
    cluster_points: int = Field(default=150, ge=10, description="Cluster points the batched ICP uses")
    cluster_yaws: int = Field(default=12, ge=1, description="Yaws tried per resting face")
    cluster_facing_cell_m: float = Field(
        default=0.008, ge=0,
        description="Single views: start poses centre the model's side the sensor sees (depth buffer in cells this large) on the cluster (0: the model's centroid)",
    )
    cluster_icp_thresholds_m: list[float] = Field(
        default=[0.03, 0.02, 0.015, 0.01, 0.008, 0.006, 0.005, 0.005], min_length=1,
        description="Pairing distance per batched ICP iteration",
    )
    cluster_icp_keep: list[int] = Field(
        default=[10000, 10000, 48, 24, 12, 8, 6, 4], min_length=1, description="Hypotheses kept after each iteration"
    )
    cluster_grid_cell_m: float = Field(
        default=0.002, ge=0,
        description="Cell of the grid the batched ICP's wide pairings look nearest model points up in (0: k-d tree only)",
    )
    cluster_grid_from_m: float = Field(
        default=0.015, gt=0, description="Batched ICP iterations pairing this far or farther use the grid"
    )
    cluster_view_ranking: bool = Field(
        default=True,
        description="Single views: the batched ICP's ties go to poses whose visible model surface the scene supports",
    )
    cluster_view_iteration: int = Field(
        default=4, ge=0, description="Batched ICP iteration from which view evidence ranks the ties"
    )
    cluster_view_points: int = Field(default=200, ge=10, description="Model points the view evidence is scored on")
    cluster_share_kept: int = Field(
        default=2, ge=0, description="Batched ICP poses kept by cluster share however the view evidence ranks them"
    )
    cluster_refine: int = Field(default=3, ge=1, description="Best poses per cluster and template refined and verified")
    cluster_refine_distances_m: list[float] = Field(
        default=[0.006, 0.003], min_length=1, description="Point-to-plane ICP (cluster onto template) stages"
    )
    cluster_refine_noise_multiple: float = Field(
        default=2.0, ge=0,
        description="Single views: no stage of it pairs within less than this many times the depth noise measured "
        "on the support (0: the distances as they are; a fused scan, seen by no one sensor, has none measured)",
    )
    cluster_refine_points: int = Field(default=3000, ge=20, description="Cluster points the refinement uses")
    cluster_refine_early_points: int = Field(
        default=1000, ge=20, description="... of which its stages before the last use this many"
    )
    cluster_min_share: float = Field(
        default=0.4, ge=0, le=1, description="Least share of the cluster a coarse pose explains to be refined"
    )
    segment_min_share: float = Field(
        default=0.9, ge=0, le=1,
        description="The same for a union of clusters or a piece of one: it must be one object whole",
    )
    cluster_share_gap: float = Field(
        default=0.1, ge=0, le=1, description="Refined only within this of the best coarse pose's cluster share"
    )
    thin_wall_m: float = Field(
        default=0.012, ge=0,
        description="Single views: model points on walls thinner than this that face away from the sensor are left out "
        "of a packed pose's ICP, and of a retried cluster fit (thin_retry_share): a thin plate's back face, that near "
        "behind the seen front, pulls the fit onto it (0: none left out)",
    )
    sensor_side_slack: float = Field(
        default=0.2, ge=0, le=1,
        description="... facing away by more than this cosine (a viewpoint estimated from bare points is a few degrees off)",
    )
    thin_retry_share: float = Field(
        default=0.8, ge=0, le=1,
        description="A cluster whose best batched ICP pose explains this share of it, but none of whose refined poses "
        "verifies, has that pose refined again leaving thin walls' back faces out (always doing so lost T-LESS "
        "parts, whose shells are 20-57 % thin walls: a start turned wrongly loses its true front); at 3 mm of "
        "noise the batched ICP's last 5 mm pairing leaves 10-15 % of a true fit's points unpaired",
    )
    fused_top_faces: bool = Field(
        default=True,
        description="Scenes of no one known sensor (fused scans) with a support: each instance kept is refined once "
        "more on its cluster leaving out the model's faces turned down towards the support (beyond "
        "sensor_side_slack), which no sensor above it saw (twin's fused scans, seeds 0-15: 1.76 -> 1.36 deg, "
        "0.77 -> 0.66 mm)",
    )
    top_faces_min_score: float = Field(
        default=0.9, ge=0,
        description="... the refined pose kept where its score is at least this share of the one it replaces",
    )
    crop_refit: bool = Field(
        default=True,
        description="Scenes of no one known sensor: an instance kept beside others (no cluster of its own) is refined "
        "again by the crop's LM-ICP and kept so where that explains the scene better (made-up parts' fused scans, "
        "seeds 0-15: a block left 10 degrees off about the vertical set within 1 degree; 66 -> 67 of 72)",
    )
    cluster_refine_iterations: int = Field(default=20, ge=1, description="Iterations per stage")
    cluster_refine_max_shift: float = Field(
        default=0.15, gt=0,
        description="A refinement moving the part's centre farther (x its diameter) slid along a face: the crop's LM-ICP refines it instead "
        "(a packed pose's fit onto the scene keeps its start)",
    )
    # The fit along the sensor's rays (rayfit.py: single views, templates with a mesh).
    ray_fit: bool = Field(
        default=True,
        description="Fit each instance of a template that has a mesh to a single view's depth along the sensor's rays, "
        "as the last step, and keep the near-symmetric turn that fits it best (point-to-plane pairing is biased near "
        "edges under a few mm of noise: from 5 deg off the truth it left small parts 3.2 deg off on average, the fit "
        "along the rays 1.3); only where the sensor is known (not searched from bare points)",
    )
    ray_fit_kernels: list[float] = Field(
        default=[5.0, 2.5], min_length=1, description="Its Tukey kernels, in sigmas of the depth noise, a stage each"
    )
    ray_fit_final_kernel: float = Field(
        default=4.0, ge=0,
        description="The kept pose's last stage of the fit, after ray_fit_kernels (sigmas; 0: none): the depth noise is "
        "Gaussian, and Tukey's kernel at 2.5 sigmas weighs down residuals well inside its spread; wider, it sets small "
        "parts closer (the bench's made-up parts, seeds 0-11: mean rotation of views 1.82 -> 1.64 deg, of cluttered "
        "views 1.68 -> 1.61). The choice among turns is made on the fits before it (ray_choice_kernel): made on the "
        "wider ones it turned twin parts wrongly in cluttered views",
    )
    ray_fit_iterations: int = Field(default=20, ge=1, description="Levenberg-Marquardt steps per stage")
    ray_choice_kernel: float = Field(
        default=2.5, gt=0,
        description="Choosing among a part's near-symmetric turns: a ray meeting a fitted turn farther off its range than "
        "this many sigmas costs what a miss costs, and a scene point seen farther past it counts as seen through",
    )
    ray_fit_points: int = Field(default=1500, ge=20, description="Rays it casts per instance (a sample of its points)")
    ray_fit_min_cos: float = Field(
        default=0.15, ge=0, lt=1,
        description="A ray meeting a face more obliquely steps the fit as if it met it at this cosine (its range moves as 1 / cos)",
    )
    ray_fit_max_turn_deg: float = Field(
        default=15.0, gt=0, description="A fit turning the part farther left it (the pose before is kept)"
    )
    # Packed hypotheses (a third generator: the template resting on the support where parts touch).
    packed_hypotheses: bool = Field(
        default=True,
        description="On a cluster too large for the template (parts that touch), also try the template resting "
        "on the support at every seed and yaw, ranked by how near the cluster's points its facing points land",
    )
    packed_seed_spacing_m: float = Field(default=0.015, gt=0, description="Seeds of the packed generator, this far apart")
    packed_cell_m: float = Field(default=0.003, gt=0, description="The packed generator's grid cells")
    packed_reach_m: float = Field(
        default=0.005, gt=0, description="A model point this far from the cluster's points earns nothing, nearer: more"
    )
    packed_sample: int = Field(default=48, ge=1, description="Facing model points each packed pose is ranked on")
    packed_climb: int = Field(
        default=32, ge=0,
        description="The best packed poses (away from known instances) climbed on the grid, turned and shifted by "
        "up to half its steps, before the distinct ones are picked (0: none)",
    )
    packed_climb_rounds: int = Field(default=6, ge=0, description="Rounds of that climb (the steps halve every second)")
    packed_climb_sample: int = Field(default=60, ge=1, description="Facing model points each climbed pose is scored on")
    packed_refine: int = Field(default=3, ge=0, description="Best distinct packed poses refined per cluster")
    packed_min_seen: float = Field(
        default=0.45, ge=0, le=1,
        description="A packed pose's instance explains at least this share of what the sensor could see of it (of "
        "the model, fused): it is tried where other parts stand, which support a wrong one in part (parts found "
        "so in the test scenes: 0.57-0.95; wrong ones: 0.23-0.36)",
    )
    packed_turns: int = Field(
        default=2, ge=1,
        description="Each refined packed pose is also tried turned about the support's normal by 1/this of a turn, "
        "and its multiples (1: not): the occupancy ranks a part turned half round about as high",
    )
    packed_distinct_deg: float = Field(default=60.0, gt=0, description="Packed poses this much turned are distinct")
    packed_refine_thresholds_m: list[float] = Field(
        default=[0.008, 0.004], min_length=1, description="Pairing distance per stage of a packed pose's ICP"
    )
    viewpoint_refine: bool = Field(
        default=True,
        description="Single views: refine the normals' estimate of the sensor to the position that sees one depth layer",
    )
    viewpoint_refine_sample: int = Field(default=6000, ge=0, description="Points the refinement uses (0: all)")
    viewpoint_lattice: bool = Field(
        default=True,
        description="Single views: fit the sensor's pinhole to the pixel grid its points lie on (a depth image's "
        "back-projection), from the estimate of the cues above; where it fits, the position is exact and the parts "
        "are fitted along its rays",
    )
    viewpoint_lattice_pairs: int = Field(default=10000, ge=100, description="Neighbour pairs the pinhole fit uses")

    def for_parts(self, diameters_m: Iterable[float]) -> DetectionConfig:
        """These settings for a request whose templates are this large across: ``voxel_m`` made
        finer where the smallest would span under ``part_voxels`` voxels (the same request
        always gets the same resolution, however it is shared out)."""
        smallest = min(diameters_m, default=np.inf)
        if self.part_voxels <= 0 or not np.isfinite(smallest):
            return self
        # In steps (nearest), so that requests of similar parts share their preparations.
        steps = max(round(smallest / self.part_voxels / self.voxel_step_m), 1)
        voxel = min(self.voxel_m, max(self.min_voxel_m, round(steps * self.voxel_step_m, 9)))
        return self if voxel == self.voxel_m else self.model_copy(update={"voxel_m": voxel})


class ScaleOutConfig(_Section):
    """How a request is shared among the live detector instances."""

    share_timeout_s: float = Field(default=60.0, gt=0, description="A peer's share is redone after this")
    discovery_timeout_s: float = Field(default=1.0, gt=0)


class DetectorSettings(ServiceSettings):
    """The detector service: when to detect, with which parameters, shared with whom."""

    service_name: ClassVar[str] = "detector"

    detection: DetectionConfig = Field(default_factory=DetectionConfig)
    scale_out: ScaleOutConfig = Field(default_factory=ScaleOutConfig)
    detect_on_new_model: bool = Field(default=True, description="Detect whenever fusion publishes a model")
    instance: str = Field(default="", description="This process's instance chunk ('' = host-pid)")
