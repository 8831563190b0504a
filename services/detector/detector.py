"""Template-based 6D detection: the stages composed (no bus, no files).

``Detector.prepare_template`` runs once per template (keypoints, frames, descriptors, the
Hough offsets, a small cloud for refinement and checks) and ``Detector.prepare_scene`` once per
scene; ``Detector.detect`` then runs, for each template::

    correspondences  nearest template descriptor of each scene keypoint, squared distance < 0.45
    Hough voting     votes for the reference point in the keypoints' local frames -> clusters
    pose             per cluster, the frame/Kabsch hypothesis most correspondences agree with
    refinement       fusion's LM-ICP on the scene points inside the instance's enlarged box
    verification     enough of the model supported, tight fit, no scene points inside the model

and finally resolves conflicts between instances (of the same or other templates) that claim
the same scene points: the better-supported one stays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from telepick.fusion.cloud import Cloud, transform_points
from telepick.fusion.register import ColouredICP, Scale
from telepick.objectdb.segment import fit_plane_ransac

from .config import DetectionConfig
from .descriptors import rgb_to_lab, shape_part, shot_descriptors
from .grouping import hough_clusters, match_descriptors, pose_of_cluster
from .keypoints import harris3d
from .surface import downsample, surface_normals

__all__ = ["Detector", "Found", "PreparedScene", "PreparedTemplate"]


@dataclass(frozen=True)
class PreparedTemplate:
    """What detection needs of a template, computed once."""

    name: str
    points: np.ndarray  # (M, 3) at the working voxel, template frame
    normals: np.ndarray
    colours: np.ndarray | None
    keypoints: np.ndarray  # (K, 3)
    frames: np.ndarray  # (K, 3, 3)
    descriptors: np.ndarray  # (K, 1344) or (K, 352)
    offsets: np.ndarray  # (K, 3): the reference point in each keypoint's frame
    reference: np.ndarray  # (3,)
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    diameter_m: float
    tree: cKDTree = field(repr=False)


@dataclass(frozen=True)
class PreparedScene:
    """A scene down-sampled, with normals, keypoints and their descriptors."""

    points: np.ndarray
    normals: np.ndarray
    colours: np.ndarray | None
    tree: cKDTree = field(repr=False)
    keypoints: np.ndarray  # indices into points
    frames: np.ndarray
    descriptors: np.ndarray  # colour SHOT when the scene has colours, else SHOT
    raw: Cloud = field(repr=False)  # the full-resolution scene, for refinement
    oriented: bool = True  # normals' signs known (given, or towards a viewpoint), not guessed


@dataclass(frozen=True)
class Found:
    """One detected instance."""

    name: str
    scene_from_model: np.ndarray
    score: float  # support (model points explained) x (1 - violation share)
    fitness: float  # share of the model's points supported by the scene
    rmse_m: float
    inliers: int
    violation: float
    bbox_min: np.ndarray  # in the scene frame (axis-aligned box of the posed model)
    bbox_max: np.ndarray
    support: np.ndarray = field(repr=False)  # scene point indices explained by this instance


class Detector:
    """The detection pipeline with one set of parameters."""

    def __init__(self, config: DetectionConfig | None = None) -> None:
        self.config = config or DetectionConfig()
        c = self.config
        self._icp = ColouredICP(
            scales=[Scale(v, i) for v, i in zip(c.icp_voxels_m, c.icp_iterations, strict=True)],
            sigma=1.0,
            adaptive_sigma=False,
            correspondence_factor=1.5,
            kernel_factor=0.5,
            max_source_points=4000,
        )

    # Public interface -----------------------------------------------------------------------
    def prepare_template(
        self,
        name: str,
        points: np.ndarray,
        *,
        normals: np.ndarray | None = None,
        colours: np.ndarray | None = None,
    ) -> PreparedTemplate:
        """Keypoints, frames and descriptors of a template cloud (its own frame)."""
        c = self.config
        cloud = downsample(points, c.voxel_m, colours=colours, normals=normals)
        tree = cKDTree(cloud.points)
        centre = cloud.points.mean(axis=0)
        # Normals estimated as the scene's are (same smoothing), signed by the given ones.
        normals_ = surface_normals(cloud.points, tree, radius_m=c.normal_radius_m, knn=c.normal_knn, viewpoint=None)
        reference = cloud.normals if cloud.normals is not None else cloud.points - centre
        flip = np.einsum("ij,ij->i", normals_, reference) < 0
        normals_[flip] *= -1
        # Templates keep (nearly) every corner-like point: a scene keypoint then always has
        # a template keypoint where it lies, whatever suppression picked in the scene.
        keypoints, frames, descriptors = self._describe(
            cloud.points, normals_, cloud.colours, tree,
            nms_radius_m=c.template_nms_radius_m, threshold=c.template_threshold,
        )  # fmt: skip
        offsets = np.einsum("kij,kj->ki", frames, centre - cloud.points[keypoints])
        extent = cloud.points.max(axis=0) - cloud.points.min(axis=0)
        return PreparedTemplate(
            name,
            cloud.points,
            normals_,
            cloud.colours,
            cloud.points[keypoints],
            frames,
            descriptors,
            offsets,
            centre,
            cloud.points.min(axis=0),
            cloud.points.max(axis=0),
            float(np.linalg.norm(extent)),
            tree,
        )

    def prepare_scene(
        self,
        points: np.ndarray,
        *,
        colours: np.ndarray | None = None,
        normals: np.ndarray | None = None,
        viewpoint: np.ndarray | None = None,
    ) -> PreparedScene:
        """Down-sample, orient normals, find keypoints and describe them."""
        c = self.config
        raw = Cloud(np.asarray(points, dtype=np.float64), None if colours is None else np.asarray(colours, np.uint8), None)
        cloud = downsample(points, c.voxel_m, colours=colours, normals=normals)
        if c.remove_plane and len(cloud) >= 3:
            # The table (or floor) holds no object and most of the points: leave it out.
            found = fit_plane_ransac(cloud.points, distance_m=c.plane_distance_m)
            if found is not None and found[1].mean() >= c.min_plane_fraction:
                cloud = cloud.select(~found[1])
        tree = cKDTree(cloud.points)
        # Normals at the working resolution; given normals (or the viewpoint) only sign them.
        normals_ = surface_normals(
            cloud.points, tree, radius_m=c.normal_radius_m, knn=c.normal_knn,
            viewpoint=viewpoint if cloud.normals is None else None,
        )  # fmt: skip
        if cloud.normals is not None:
            flip = np.einsum("ij,ij->i", normals_, cloud.normals) < 0
            normals_[flip] *= -1
        keypoints, frames, descriptors = self._describe(cloud.points, normals_, cloud.colours, tree)
        oriented = normals is not None or viewpoint is not None
        return PreparedScene(cloud.points, normals_, cloud.colours, tree, keypoints, frames, descriptors, raw, oriented)

    def detect(self, scene: PreparedScene, templates: list[PreparedTemplate]) -> list[Found]:
        """Every verified instance of the templates in the scene, best first."""
        candidates: list[Found] = []
        for template in templates:
            candidates.extend(self.detect_template(scene, template))
        return self.resolve(candidates)

    def detect_template(self, scene: PreparedScene, template: PreparedTemplate) -> list[Found]:
        """Verified instances of one template (before conflicts with other templates)."""
        c = self.config
        scene_desc, template_desc = self._comparable(scene, template)
        # Correspondences.
        s_idx, t_idx, _ = match_descriptors(scene_desc, template_desc, max_squared_distance=c.max_squared_distance)
        if len(s_idx) < c.min_votes:
            return []
        s_points = scene.points[scene.keypoints[s_idx]]
        s_frames = scene.frames[s_idx]
        # Hough voting for the reference point.
        clusters = hough_clusters(
            s_points, s_frames, template.offsets[t_idx], bin_m=c.hough_bin_m, min_votes=c.min_votes, max_clusters=c.max_clusters
        )
        found: list[Found] = []
        for number, cluster in enumerate(clusters):
            m = cluster.members
            # Pose per cluster.
            pose, agree = pose_of_cluster(
                s_points[m], s_frames[m], template.keypoints[t_idx[m]], template.frames[t_idx[m]],
                inlier_m=c.pose_inlier_m, seed=number,
            )  # fmt: skip
            if agree.sum() < min(3, c.min_votes):
                continue
            # A cheap look before refining: does the pose put the model near scene points at all?
            if self._support(scene, template, pose, 3 * c.inlier_m)[0] < 0.5 * c.min_fitness:
                continue
            # Refinement and verification.
            pose = self._refine(scene, template, pose)
            instance = self._verify(scene, template, pose)
            if instance is not None:
                found.append(instance)
        return self.resolve(found)[: c.max_instances]

    def resolve(self, candidates: list[Found]) -> list[Found]:
        """Best first; drop an instance whose scene support a better one mostly claims."""
        kept: list[Found] = []
        claimed = np.zeros(0, dtype=np.int64)
        for candidate in sorted(candidates, key=lambda f: -f.score):
            if len(candidate.support) and len(claimed):
                shared = np.isin(candidate.support, claimed, assume_unique=False).mean()
                if shared > self.config.max_overlap:
                    continue
            kept.append(candidate)
            claimed = np.union1d(claimed, candidate.support)
        return kept

    # Private interface ----------------------------------------------------------------------
    def _describe(
        self,
        points: np.ndarray,
        normals: np.ndarray,
        colours: np.ndarray | None,
        tree: cKDTree,
        *,
        nms_radius_m: float | None = None,
        threshold: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = self.config
        keypoints = harris3d(
            points, normals, radius_m=c.harris_radius_m,
            nms_radius_m=c.harris_nms_radius_m if nms_radius_m is None else nms_radius_m,
            threshold=c.harris_threshold if threshold is None else threshold, tree=tree,
        )  # fmt: skip
        lab = rgb_to_lab(colours) if (colours is not None and c.colour) else None
        descriptors, frames = shot_descriptors(
            points, normals, points[keypoints], radius_m=c.descriptor_radius_m, lab=lab,
            keypoint_lab=None if lab is None else lab[keypoints], tree=tree, max_neighbours=c.descriptor_max_neighbours,
        )  # fmt: skip
        return keypoints, frames, descriptors

    @staticmethod
    def _comparable(scene: PreparedScene, template: PreparedTemplate) -> tuple[np.ndarray, np.ndarray]:
        """Both as colour SHOT when both have colour, else both as SHOT."""
        if scene.descriptors.shape[1] == template.descriptors.shape[1]:
            return scene.descriptors, template.descriptors
        s = shape_part(scene.descriptors) if scene.descriptors.shape[1] > template.descriptors.shape[1] else scene.descriptors
        t = shape_part(template.descriptors) if template.descriptors.shape[1] > s.shape[1] else template.descriptors
        return s, t

    def _support(
        self, scene: PreparedScene, template: PreparedTemplate, pose: np.ndarray, distance_m: float
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """(share of model points supported, distances (inf: unsupported), scene index).

        A model point is supported by its nearest scene point within ``distance_m`` whose
        normal agrees with the model's there: a surface seen from the other side (a model
        upside down in the table) supports nothing. Where the scene's normal signs were only
        guessed (no normals, no viewpoint) the lines are compared instead.
        """
        moved = transform_points(pose, template.points)
        distance, index = scene.tree.query(moved, distance_upper_bound=distance_m, workers=-1)
        found = np.isfinite(distance)
        cos = np.einsum("ij,ij->i", template.normals[found] @ pose[:3, :3].T, scene.normals[index[found]])
        if not scene.oriented:  # guessed signs: only the normals' lines can be compared
            cos = np.abs(cos)
        found[found] = cos >= self.config.normal_agreement
        distance = np.where(found, distance, np.inf)
        return float(found.mean()), distance, index

    def _crop(self, scene: PreparedScene, template: PreparedTemplate, pose: np.ndarray, cloud: Cloud) -> np.ndarray:
        """Indices of ``cloud`` inside the posed template's box enlarged by the margin."""
        local = transform_points(np.linalg.inv(pose), cloud.points)
        margin = self.config.crop_margin_m
        inside = np.all((local >= template.bbox_min - margin) & (local <= template.bbox_max + margin), axis=1)
        return np.flatnonzero(inside)

    def _refine(self, scene: PreparedScene, template: PreparedTemplate, pose: np.ndarray) -> np.ndarray:
        """LM-ICP (fusion's, geometric) of the template onto the scene around the instance."""
        crop = scene.raw.select(self._crop(scene, template, pose, scene.raw))
        if len(crop) < 20:
            return pose
        source = Cloud(template.points, None, template.normals)
        result = self._icp.register(source, Cloud(crop.points), initial=pose)
        return result.target_from_source

    def _verify(self, scene: PreparedScene, template: PreparedTemplate, pose: np.ndarray) -> Found | None:
        """The instance if the refined pose is well supported and contradicts nothing."""
        c = self.config
        fitness, distance, index = self._support(scene, template, pose, c.inlier_m)
        supported = np.isfinite(distance)
        inliers = int(supported.sum())
        if inliers < c.min_inliers or fitness < c.min_fitness:
            return None
        rmse = float(np.sqrt(np.mean(distance[supported] ** 2)))
        if rmse > c.max_rmse_m:
            return None
        # Scene points inside the posed model (behind its surface by more than two inlier
        # distances) cannot be: a solid hides what is inside it.
        near = self._crop(scene, template, pose, Cloud(scene.points))
        local = transform_points(np.linalg.inv(pose), scene.points[near])
        d, nearest = template.tree.query(local, workers=-1)
        signed = np.einsum("ij,ij->i", local - template.points[nearest], template.normals[nearest])
        inside = int(np.count_nonzero((signed < -2 * c.inlier_m) & (d > 2 * c.inlier_m)))
        violation = inside / max(inliers, 1)
        if violation > c.max_violation:
            return None
        support = np.unique(index[supported])
        moved = transform_points(pose, template.points)
        return Found(
            template.name,
            pose,
            float(inliers * (1.0 - violation)),
            fitness,
            rmse,
            inliers,
            violation,
            moved.min(axis=0),
            moved.max(axis=0),
            support,
        )
