"""Fusion's settings: every default in one place, one model per concern.

The registration defaults follow the paper's pipeline, after Park, Zhou and Koltun's coloured ICP:
sigma = 0.968, voxel scales 4, 2, 1 cm (at most 50, 30, 8 iterations; the texture-less path adds
``release_iterations`` at 1 cm). Against the fused model the finest scale is 1.5 cm
(``model.min_voxel_m``): the model's points are 1 cm apart.
Override any key from a YAML file or ``TELEPICK_FUSION_<SECTION>__<KEY>`` variables.
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from telepick.config import ServiceSettings

__all__ = [
    "CoarseConfig",
    "FusionSettings",
    "MeshConfig",
    "ModelConfig",
    "PreprocessConfig",
    "RegistrationConfig",
    "StreamConfig",
    "TrackingConfig",
]

Vector3 = tuple[float, float, float]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PreprocessConfig(_Section):
    """From an RGB-D frame to a clean cloud."""

    depth_min_m: float = Field(default=0.1, ge=0, description="Nearer depth is dropped")
    depth_max_m: float = Field(default=3.0, gt=0, description="Farther depth is dropped")
    pixel_stride: int = Field(
        default=0, ge=0,
        description="Use every k-th row and column; 0: about 320 columns (2 at 640x480: a 1 cm model needs no more)",
    )
    workspace_min_m: Vector3 | None = Field(
        default=None, description="Pass-through box corner in the world frame (None: no box)"
    )
    workspace_max_m: Vector3 | None = None
    outlier_radius_m: float = Field(default=0.03, gt=0, description="Radius outlier removal radius")
    outlier_min_neighbours: int = Field(default=6, ge=0, description="Fewer neighbours: outlier")
    expected_width: int | None = Field(default=None, gt=0, description="Frames of another size are refused")
    expected_height: int | None = Field(default=None, gt=0)

    @model_validator(mode="after")
    def _box_complete(self) -> PreprocessConfig:
        if (self.workspace_min_m is None) != (self.workspace_max_m is None):
            raise ValueError("workspace_min_m and workspace_max_m come together")
        if self.depth_min_m >= self.depth_max_m:
            raise ValueError("depth_min_m must be below depth_max_m")
        return self


class RegistrationConfig(_Section):
    """Fine alignment: the LM coloured ICP (see telepick.fusion.register)."""

    voxel_sizes_m: list[float] = Field(default=[0.04, 0.02, 0.01], min_length=1)
    max_iterations: list[int] = Field(default=[50, 30, 8], min_length=1)
    sigma: float = Field(default=0.968, ge=0, le=1, description="Weight of geometry vs colour")
    adaptive_sigma: bool = Field(
        default=True, description="Set sigma per iteration from the residual spreads (inverse variance)"
    )
    colour_confidence: float = Field(default=1.0, gt=0, description="Adaptive sigma: trust in colour")
    correspondence_factor: float = Field(default=1.5, gt=0, description="x voxel = max pair distance")
    finest_correspondence_factor: float | None = Field(
        default=1.0, gt=0,
        description="The finest scale's own correspondence_factor on geometry alone (None: the same). Wide pairs "
        "reach a far start at the coarse scales; at the finest they match points to surfaces they do not lie on "
        "and bend the rotation (the coloured path keeps correspondence_factor: its colour term wants the reach)",
    )
    kernel_factor: float = Field(default=0.5, ge=0, description="x pair distance = Huber threshold (0: L2)")
    colour_kernel: float = Field(default=0.1, ge=0, description="Huber threshold of the colour residual")
    lm_tau: float = Field(default=1e-4, gt=0, description="Initial damping = tau * max(diag H)")
    convergence_factor: float = Field(
        default=0.02, gt=0, description="A scale ends when a step moves points less than this x voxel"
    )
    max_source_points: int = Field(default=5000, ge=100, description="Source sub-sample per scale")
    knn: int = Field(default=10, ge=4, description="Neighbours for normals and colour gradients")
    normal_radius_factor: float = Field(default=2.0, gt=0, description="x voxel = neighbour radius")
    texture_threshold: float = Field(
        default=0.006, ge=0, description="Median intensity change per voxel below which colour is ignored"
    )
    wide_voxel_factor: float = Field(
        default=2.0, ge=0,
        description="Target normals from a wide fit (knn neighbours within wide_radius_factor voxels, on a copy "
        "at this x voxel) where it is planar, from the narrow fit elsewhere (edges); 0: the narrow fit alone",
    )
    wide_radius_factor: float = Field(default=4.0, gt=0, description="x voxel = wide neighbour radius")
    texture_sample: int | None = Field(
        default=2000, ge=100,
        description="The texture test runs on this many target points first; all gradients only if textured",
    )
    max_input_points: int | None = Field(
        default=80000, ge=1000,
        description="Clouds with more points are thinned (a fixed-seed random pick) before the finest voxels (None: all)",
    )
    fallback_motion_factor: float = Field(default=3.0, gt=0)
    fallback_fitness_drop: float = Field(default=0.1, ge=0)
    degeneracy_ratio: float = Field(
        default=0.005, ge=0, lt=1,
        description="Texture-less targets: translation directions with less than this share of the best-constrained "
        "direction's information (rotations as displacement at the source's radius) are held at the start "
        "(a slide along a crease; 0: none are)",
    )
    degenerate_condition: float = Field(
        default=10000.0, ge=0,
        description="Texture-less, no prior: a geometric fit whose normal equations' condition number exceeds this "
        "is redone with the colour term, which, however faint, is all that pins what the geometry leaves free "
        "(a table seen from above: the turn about its normal); kept unless it moves too far or loses fitness (0: never)",
    )
    release_iterations: int = Field(
        default=5, ge=0,
        description="Texture-less, no prior: this many iterations at the finest scale after the held schedule "
        "with nothing held, so that the rotation is not bent by a held translation (0: none)",
    )

    @model_validator(mode="after")
    def _schedule(self) -> RegistrationConfig:
        if len(self.voxel_sizes_m) != len(self.max_iterations):
            raise ValueError("voxel_sizes_m and max_iterations need one entry per scale")
        return self


class CoarseConfig(_Section):
    """Global alignment (FPFH + RANSAC) when there is no prior or the fine fit is poor."""

    voxel_m: float = Field(default=0.05, gt=0)
    distance_factor: float = Field(default=1.5, gt=0, description="x voxel = RANSAC inlier distance")
    max_iterations: int = Field(default=100000, ge=1)
    confidence: float = Field(default=0.999, gt=0, lt=1)
    min_fitness: float = Field(
        default=0.3, ge=0, le=1, description="A fine fit below this is retried from RANSAC"
    )


class ModelConfig(_Section):
    """The merged cloud of the cell."""

    dedup_radius_m: float = Field(default=0.01, gt=0, description="New points this close to the model are dropped")
    max_points: int = Field(default=2_000_000, ge=1000, description="Past this the model is thinned")
    merge_min_translation_m: float = Field(
        default=0.005, ge=0,
        description="A frame is merged only once the camera moved this far (or turned, below) since the last merge: "
        "a still camera's sensor noise would otherwise grow the model frame after frame",
    )
    merge_min_rotation_deg: float = Field(default=0.5, ge=0)
    target: Literal["model", "frame"] = Field(
        default="model", description="Register to the model built so far, or to the previous frame"
    )
    min_voxel_m: float = Field(
        default=0.015, ge=0,
        description="Registration against the model runs no finer than this voxel: the model's points are "
        "dedup_radius_m apart, so finer voxels hold one point each, average none of its noise, and bend the fit "
        "(a frame target keeps registration.voxel_sizes_m)",
    )
    target_model_normals: bool = Field(
        default=False,
        description="Register against the model's own normals (one frame's narrow fit each); False: the target's "
        "normals are fitted on the model crop as on a frame (wide where planar, narrow at edges)",
    )
    target_radius_factor: float | None = Field(
        default=3.0, gt=0,
        description="x voxel = neighbour radius of the model target's normals and colour gradients (None: "
        "registration.normal_radius_factor). Dedup keeps about 6 in 10 of a frame's voxels, so 2 voxels hold "
        "too few neighbours for an unbiased fit",
    )
    target_margin_m: float = Field(default=0.1, ge=0, description="Model crop margin around the frame")
    target_reuse_translation_m: float = Field(
        default=0.1, ge=0, description="The prepared target is reused while the camera moved less than this"
    )
    target_reuse_rotation_deg: float = Field(default=8.0, ge=0, description="... and turned less than this")
    target_reuse_growth: float = Field(
        default=0.1, ge=0, description="... and the model grew by less than this share of the target"
    )


class TrackingConfig(_Section):
    """Frames with a prior (the robot's forward kinematics): the fast path first, and the prior's
    trust region.

    Tracking runs some of the scales only, on a coarser-voxel source and with few iterations:
    the finest alone when the prior's 3-sigma displacement of the scene (``prior_sigma_*``, the
    camera error plus the rotation error at the scene's depth) is within the finest scale's
    correspondence distance, else the coarsest and the finest (``levels``), the coarse one only
    where the prior overlaps the model well (``coarse_min_fitness``). A frame
    whose prior barely overlaps the model, or whose tracked fit loses fitness against its own
    start while below ``min_fitness``, takes the full coarse-to-fine schedule instead. Whatever
    path ran, a result that corrects the prior by more than ``max_correction_m`` or
    ``max_correction_deg`` (from the prior times the last frame's correction of its own prior,
    with ``carry_bias``: the model's drift and a hand-eye error change slowly, a failure jumps)
    is taken as a registration failure (a slide along planes, a wrong
    minimum at little overlap): the plausible tracked result, else the prior itself, is kept.
    ``prior_sigma_*`` make the prior a Gaussian term of the registration's objective (a maximum a
    posteriori pose; see telepick.fusion.register), with the points worth ``prior_data_points``
    independent residuals against it; directions the points barely constrain are held at the
    prior (``registration.degeneracy_ratio``).
    """

    enabled: bool = True
    carry_bias: bool = Field(
        default=True, description="Centre the trust region on the prior times the last frame's correction"
    )
    min_prior_fitness: float = Field(
        default=0.15, ge=0, le=1, description="Fitness of the prior at the finest scale needed to track"
    )
    levels: list[int] = Field(
        default=[0, 2], min_length=1, description="Scales tracking runs (indices of registration.voxel_sizes_m)"
    )
    max_iterations: list[int] = Field(default=[6, 10], min_length=1, description="LM iterations per tracked level")
    coarse_min_fitness: float = Field(
        default=0.7, ge=0, le=1, description="Below this start fitness tracking runs its last (finest) level only"
    )
    source_points: int = Field(default=10000, ge=100, description="Source sub-sample per tracked scale")
    source_voxel_m: float | None = Field(
        default=0.03, gt=0, description="Tracked source down-sampled to this voxel (None: the scale's)"
    )
    min_fitness: float = Field(
        default=0.4, ge=0, le=1, description="A tracked fit below this and below its start is redone"
    )
    prior_sigma_m: float | None = Field(
        default=0.003, gt=0, description="The prior's error per axis (1 sigma), metres; None: no prior term"
    )
    prior_sigma_deg: float = Field(default=0.3, gt=0, description="The prior's rotation error per axis, degrees")
    prior_data_points: float | None = Field(
        default=0.2, gt=0,
        description="What the registration's points weigh against the prior term, in independent residuals "
        "(their errors are correlated: the model's drift, voxel sampling); None: each point is one. "
        "Counted one each, a table with a few parts (sliding barely constrained) walks 1-2 cm off a 2 mm prior",
    )
    max_correction_m: float = Field(default=0.03, gt=0, description="Largest believable prior error, metres")
    max_correction_deg: float = Field(default=2.0, gt=0, description="Largest believable prior error, degrees")

    @model_validator(mode="after")
    def _levels(self) -> TrackingConfig:
        if len(self.levels) != len(self.max_iterations):
            raise ValueError("tracking.levels and tracking.max_iterations need one entry each")
        if self.levels != sorted(set(self.levels)) or self.levels[0] < 0:
            raise ValueError("tracking.levels must be increasing scale indices")
        return self


class MeshConfig(_Section):
    """Screened Poisson reconstruction."""

    depth: int = Field(default=9, ge=4, le=12, description="Octree depth")
    density_quantile: float = Field(default=0.05, ge=0, lt=1, description="Trim the lowest-density share")
    scale: float = Field(default=1.1, gt=1)


class StreamConfig(_Section):
    """What the service reads and how often it publishes."""

    camera: str = Field(default="*", description="Camera instance chunk of capture/rgbd/<camera>")
    use_prior: bool = Field(default=True, description="Start from the frame's world_from_camera")
    cloud_period_s: float = Field(default=1.0, gt=0, description="Least time between model clouds")


class FusionSettings(ServiceSettings):
    """Every setting of the fusion service."""

    service_name: ClassVar[str] = "fusion"

    preprocess: PreprocessConfig = Field(default_factory=PreprocessConfig)
    registration: RegistrationConfig = Field(default_factory=RegistrationConfig)
    coarse: CoarseConfig = Field(default_factory=CoarseConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)
    mesh: MeshConfig = Field(default_factory=MeshConfig)
    stream: StreamConfig = Field(default_factory=StreamConfig)
