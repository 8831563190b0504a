"""Settings of the capture service (every default lives here; env: ``TELEPICK_CAPTURE_*``)."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field

from telepick.config import ServiceSettings

__all__ = [
    "CaptureSettings",
    "DatasetSettings",
    "DepthNoiseSettings",
    "HandEyeSettings",
    "LightingSettings",
    "RealSenseSettings",
    "SimCameraSettings",
]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DepthNoiseSettings(_Section):
    """A ZED-mini-like stereo depth model: disparity noise, so the error grows with depth^2."""

    baseline_m: float = Field(default=0.063, gt=0, description="Stereo baseline (ZED mini: 63 mm)")
    disparity_sigma_px: float = Field(default=0.15, ge=0, description="Disparity noise (1 sigma)")
    min_depth_m: float = Field(default=0.10, ge=0, description="Nearer than this: no depth")
    max_depth_m: float = Field(default=2.0, gt=0, description="Farther than this: no depth")
    grazing_start_deg: float = Field(default=70.0, ge=0, le=90, description="Holes begin at this incidence")
    grazing_full_deg: float = Field(default=85.0, ge=0, le=90, description="No depth beyond this incidence")
    edge_jump: float = Field(default=0.03, ge=0, description="Relative depth jump that marks an edge (no depth)")
    stereo_occlusion: bool = Field(default=True, description="No depth where the right camera is occluded")


class HandEyeSettings(_Section):
    """Where the camera sits on the flange (``tool0_from_camera``) and how wrong the calibration is.

    The renderer uses the true mount, nominal composed with the error; frames carry the FK prior
    computed with the nominal one.
    """

    translation_m: tuple[float, float, float] = (0.0, -0.075, 0.045)
    rotation_rpy_deg: tuple[float, float, float] = (15.0, 0.0, 0.0)
    error_translation_m: float = Field(default=0.002, ge=0, description="Calibration error, metres")
    error_rotation_deg: float = Field(default=0.2, ge=0, description="Calibration error, degrees")
    error_seed: int = Field(default=0, ge=0, description="Seed of the error's direction")


class LightingSettings(_Section):
    """Cell lighting for Lambertian shading: ambient plus ceiling point lights."""

    ambient: float = Field(default=0.30, ge=0, le=1)
    lights_m: list[tuple[float, float, float]] = Field(default_factory=lambda: [(-0.5, -0.3, 1.15), (0.5, 0.3, 1.15)])
    light_intensity: float = Field(default=0.45, ge=0)
    colour_noise_sigma: float = Field(default=1.5, ge=0, description="Sensor noise, 8-bit levels")


class SimCameraSettings(_Section):
    """The simulated camera: ZED-mini-like intrinsics (HD720 scaled to 640x480 by default)."""

    width: int = Field(default=640, gt=0)
    height: int = Field(default=480, gt=0)
    fx: float = Field(default=350.0, gt=0)
    fy: float = Field(default=350.0, gt=0)
    cx: float = 319.5
    cy: float = 239.5
    depth_scale: float = Field(default=5000.0, gt=0, description="Depth png units per metre")
    render_robot: bool = Field(default=True, description="Render the arm and gripper too")
    noise: DepthNoiseSettings = Field(default_factory=DepthNoiseSettings)
    hand_eye: HandEyeSettings = Field(default_factory=HandEyeSettings)
    lighting: LightingSettings = Field(default_factory=LightingSettings)
    seed: int = Field(default=0, ge=0, description="Seed of the image noise")

    def scaled(self, width: int, height: int) -> SimCameraSettings:
        """The same camera at another resolution (same field of view)."""
        sx, sy = width / self.width, height / self.height
        return self.model_copy(
            update={
                "width": width,
                "height": height,
                "fx": self.fx * sx,
                "fy": self.fy * sy,
                "cx": (self.cx + 0.5) * sx - 0.5,
                "cy": (self.cy + 0.5) * sy - 0.5,
            }
        )


class DatasetSettings(_Section):
    """Play a TUM-layout folder."""

    path: Path | None = None
    fps: float | None = Field(default=None, gt=0, description="None: the recorded rate")
    loop: bool = False


class RealSenseSettings(_Section):
    """An Intel RealSense through Open3D."""

    serial: str = Field(default="", description="Device serial ('' = the first one)")
    config_json: Path | None = Field(default=None, description="An Open3D RealSense config file")


class CaptureSettings(ServiceSettings):
    """The capture service: which source, which camera name, at what rate."""

    service_name: ClassVar[str] = "capture"

    source: Literal["sim", "dataset", "realsense"] = "sim"
    camera: str = Field(default="wrist", description="Instance chunk of capture/rgbd/<camera>")
    fps: float = Field(default=30.0, gt=0, le=120)
    sim: SimCameraSettings = Field(default_factory=SimCameraSettings)
    dataset: DatasetSettings = Field(default_factory=DatasetSettings)
    realsense: RealSenseSettings = Field(default_factory=RealSenseSettings)
