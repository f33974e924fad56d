"""Parameters of the simulator, one documented, physically motivated default each.

Values left ``None`` take the preset's default (``PRESET_DEFAULTS``): the field robot drives faster
and slips more on soil than the glasshouse robot on its pipe rails.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Preset = Literal["field", "glasshouse"]
BagFormat = Literal["ros1", "mcap", "sqlite3"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class ColourNoise(_Strict):
    """Colour camera nuisances (RealSense D435i RGB module-like)."""

    exposure_drift: float = Field(0.04, ge=0, description="std of the log-exposure random walk per sqrt(s)")
    white_balance_drift: float = Field(0.015, ge=0, description="std of per-channel log-gain random walk per sqrt(s)")
    vignetting: float = Field(0.25, ge=0, le=1, description="brightness loss at the image corners (cos^4-like)")
    read_noise: float = Field(1.5, ge=0, description="read noise std, in 8-bit digital numbers")
    shot_noise: float = Field(0.6, ge=0, description="shot noise std at full scale is sqrt(shot_noise*255) DN")
    exposure_time_ms: float = Field(8.0, ge=0, description="exposure time: motion blur = speed x exposure")
    glare_probability: float = Field(0.03, ge=0, le=1, description="chance per frame of a sun/lamp glare blob")
    jpeg: bool = Field(False, description="publish /camera/color/image_raw/compressed (jpeg) instead of raw rgb8")
    jpeg_quality: int = Field(90, ge=10, le=100)


class DepthNoise(_Strict):
    """Depth nuisances of an active-stereo sensor (D435i: error grows with the square of range)."""

    sigma_at_1m: float = Field(0.002, ge=0, description="depth noise std at 1 m, in metres; scales with z^2")
    min_range: float = Field(0.28, gt=0, description="closer readings are lost (D435i min-Z at 848x480 ~0.28 m)")
    max_range: float = Field(3.0, gt=0, description="farther readings are lost")
    edge_holes: float = Field(0.6, ge=0, le=1, description="chance a pixel at a depth edge (> 3 cm jump) is lost")
    dark_dropout: float = Field(0.25, ge=0, le=1, description="chance a pixel on a dark surface is lost")
    dark_albedo: float = Field(
        0.05, ge=0, le=1,
        description="visible albedo below which a surface counts as dark. Low, because the IR projector sees "
        "foliage bright (NIR reflectance ~0.5) even where it is dark green: only wet soil or black plastic drop out",
    )
    random_dropout: float = Field(0.002, ge=0, le=1, description="isolated missing pixels")


class OdometryNoise(_Strict):
    """Wheel odometry errors: scale error, slip events and white noise, integrated at 50 Hz."""

    rate_hz: float = Field(50.0, gt=0)
    scale_error: float | None = Field(None, description="relative wheel-radius error (preset default)")
    slip_rate: float | None = Field(None, ge=0, description="slip events per second (preset default)")
    slip_magnitude: float | None = Field(None, ge=0, description="extra relative forward speed during a slip")
    slip_duration: float = Field(0.6, gt=0, description="mean slip event length, s")
    speed_noise: float = Field(0.01, ge=0, description="relative white noise on measured speed")
    yaw_rate_noise: float = Field(0.005, ge=0, description="rad/s white noise on measured yaw rate")


class ImuNoise(_Strict):
    """IMU errors (BMI055-like, as in the D435i): constant bias plus white noise, 200 Hz."""

    rate_hz: float = Field(200.0, gt=0)
    gyro_noise: float = Field(0.003, ge=0, description="rad/s per sample")
    gyro_bias: float = Field(0.002, ge=0, description="rad/s, std of the constant bias per axis")
    accel_noise: float = Field(0.03, ge=0, description="m/s^2 per sample")
    accel_bias: float = Field(0.05, ge=0, description="m/s^2, std of the constant bias per axis")


class SceneParams(_Strict):
    """What grows in front of the camera."""

    weed_density: float = Field(12.0, ge=0, description="weeds per square metre (field)")
    row_spacing: float = Field(0.5, gt=0, description="distance between crop rows, m (field)")
    plant_spacing: float = Field(0.2, gt=0, description="distance between crop plants in a row, m (field)")
    growth_stage: float = Field(0.6, ge=0, le=1, description="0 = seedlings, 1 = canopy closing (field)")
    fruit_per_plant: float = Field(3.0, ge=0, description="mean fruit per pepper plant (glasshouse)")
    clutter: float = Field(1.0, ge=0, description="relative amount of fruit-like clutter: tape, clips (glasshouse)")


PRESET_DEFAULTS: dict[str, dict[str, float]] = {
    # SB20-like: field robot on soil at 0.4 m/s; wheels slip on loose soil.
    "field": {"speed": 0.4, "camera_height": 0.9, "scale_error": 0.03, "slip_rate": 0.15, "slip_magnitude": 0.35},
    # BUP20-like: pipe-rail trolley at 0.2 m/s; steel wheels on rails barely slip.
    "glasshouse": {"speed": 0.2, "camera_height": 1.0, "scale_error": 0.01, "slip_rate": 0.02, "slip_magnitude": 0.1},
}


class SimulateConfig(_Strict):
    """``croptrail simulate``: synthetic robot recordings written as real bags."""

    preset: Preset = "field"
    out: str = Field("data/bags", description="output folder; one bag per recording")
    format: BagFormat = "ros1"
    recordings: int = Field(4, ge=1, le=1000)
    duration: float = Field(12.0, gt=0, description="seconds per recording")
    width: int = 640
    height: int = 480
    fps: float = Field(15.0, description="camera rate, Hz")
    seed: int = 0
    speed: float | None = Field(None, description="robot speed m/s (preset default)")
    camera_height: float | None = Field(None, gt=0, description="camera mount height above the ground, m (preset default)")
    horizontal_fov_deg: float = Field(69.0, gt=10, lt=170, description="D435i colour HFOV")
    stamp_jitter_ms: float = Field(1.5, ge=0, description="std of camera stamp jitter")
    drop_probability: float = Field(0.0, ge=0, lt=1, description="chance a camera frame is dropped")
    label_every: int = Field(10, ge=1, description="labels are published on every k-th frame")
    preview: str | None = Field(None, description="write a contact sheet PNG of a few frames here")
    colour: ColourNoise = ColourNoise()
    depth: DepthNoise = DepthNoise()
    odometry: OdometryNoise = OdometryNoise()
    imu: ImuNoise = ImuNoise()
    scene: SceneParams = SceneParams()

    @model_validator(mode="after")
    def _check(self) -> SimulateConfig:
        if not (0 < self.fps <= 120):
            raise ValueError(f"fps must be in (0, 120], got {self.fps}")
        if self.speed is not None and self.speed <= 0:
            raise ValueError(f"speed must be positive, got {self.speed} m/s")
        for name, size in (("width", self.width), ("height", self.height)):
            if size < 64 or size > 2048 or size % 16:
                raise ValueError(
                    f"{name} {size} is not supported: image sides must be multiples of 16 in [64, 2048] "
                    "(the UNet's four poolings need sides divisible by 16)"
                )
        if self.depth.min_range >= self.depth.max_range:
            raise ValueError("depth.min_range must be below depth.max_range")
        return self

    def preset_value(self, name: str) -> float:
        """A parameter that defaults per preset: the given value, else the preset's default."""
        own = getattr(self, name, None)
        if own is None:
            own = getattr(self.odometry, name, None)
        return float(own if own is not None else PRESET_DEFAULTS[self.preset][name])
