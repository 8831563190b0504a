"""Settings of the detector (every default lives here; env: ``TELEPICK_DETECTOR_*``).

Defaults are the paper's where it gives them (colour SHOT, squared descriptor distance < 0.45)
and otherwise tuned on the twin's T-LESS parts (4-12 cm): a 4 mm working voxel, 3 cm descriptor
support, 1 cm Hough bins.
"""

from __future__ import annotations

from typing import ClassVar

from pydantic import BaseModel, ConfigDict, Field

from telepick.config import ServiceSettings

__all__ = ["DetectionConfig", "DetectorSettings", "ScaleOutConfig"]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DetectionConfig(_Section):
    """Every parameter of the detection pipeline, in metres where it is a length."""

    voxel_m: float = Field(default=0.004, gt=0, description="Working resolution of scene and templates")
    normal_radius_m: float = Field(default=0.012, gt=0)
    normal_knn: int = Field(default=16, ge=3)
    remove_plane: bool = Field(default=True, description="Drop the scene's largest plane (the table) first")
    plane_distance_m: float = Field(default=0.005, gt=0, description="Plane inlier distance")
    min_plane_fraction: float = Field(default=0.2, ge=0, le=1, description="Smaller planes are kept")
    harris_radius_m: float = Field(default=0.012, gt=0, description="Neighbourhood of the normals' covariance")
    harris_nms_radius_m: float = Field(default=0.005, gt=0, description="Non-maximum suppression radius")
    template_nms_radius_m: float = Field(
        default=0.0, ge=0, description="Template keypoints' suppression radius (0: every point above the threshold)"
    )
    template_threshold: float = Field(default=0.002, ge=0, description="Harris threshold on templates")
    harris_threshold: float = Field(default=0.002, ge=0, description="On det(mean n n^T); a cube corner has 1/27")
    descriptor_radius_m: float = Field(default=0.03, gt=0, description="SHOT support radius (and its frame's)")
    descriptor_max_neighbours: int = Field(default=160, ge=0, description="0: all in the radius")
    colour: bool = Field(default=True, description="Colour SHOT (1344) where template and scene have colours")
    max_squared_distance: float = Field(default=0.45, gt=0, le=4, description="Correspondence threshold")
    hough_bin_m: float = Field(default=0.015, gt=0, description="Radius of a Hough peak")
    min_votes: int = Field(default=4, ge=1, description="Fewer votes are no instance")
    max_clusters: int = Field(default=12, ge=1, description="Hough peaks tried per template")
    pose_inlier_m: float = Field(default=0.01, gt=0, description="A correspondence agrees with a pose within this")
    crop_margin_m: float = Field(default=0.015, ge=0, description="The instance's box is enlarged by this for ICP")
    icp_voxels_m: list[float] = Field(default=[0.004, 0.002], min_length=1, description="LM-ICP scales, coarse first")
    icp_iterations: list[int] = Field(default=[25, 25], min_length=1)
    inlier_m: float = Field(default=0.004, gt=0, description="A model point is supported within this")
    normal_agreement: float = Field(default=0.7, ge=-1, le=1, description="Least cos between supporting normals")
    min_fitness: float = Field(default=0.12, ge=0, le=1, description="Least share of the model supported")
    min_inliers: int = Field(default=40, ge=1, description="Least supported model points")
    max_violation: float = Field(default=0.2, ge=0, le=1, description="Most scene points inside the model, per inlier")
    max_rmse_m: float = Field(default=0.003, gt=0, description="Most inlier RMSE after refinement")
    max_overlap: float = Field(default=0.3, ge=0, le=1, description="Most shared scene support with a better instance")
    max_instances: int = Field(default=10, ge=1, description="Most instances of one template")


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
