"""Parameters of the simulator, one documented, physically motivated default each.

Values left ``None`` take the preset's default (``PRESET_DEFAULTS``): the field robot drives faster
and slips more on soil than the glasshouse robot on its pipe rails.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from stages.options import option

Preset = Literal["field", "glasshouse"]
BagFormat = Literal["ros1", "mcap", "sqlite3"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


def _ordered(model: BaseModel, where: str, low: str, high: str) -> None:
    """A range given as two fields: the low end must not exceed the high end."""
    lo, hi = getattr(model, low), getattr(model, high)
    if lo > hi:
        raise ValueError(f"{where}.{low} ({lo}) must not exceed {where}.{high} ({hi})")


class ColourNoise(_Strict):
    """Colour camera nuisances (RealSense D435i RGB module-like)."""

    exposure_drift: float = Field(0.04, ge=0, description="std of the log-exposure random walk per sqrt(s)")
    white_balance_drift: float = Field(0.015, ge=0, description="std of per-channel log-gain random walk per sqrt(s)")
    vignetting: float = Field(0.25, ge=0, le=1, description="brightness loss at the image corners (cos^4-like)")
    read_noise: float = Field(1.5, ge=0, description="read noise std, in 8-bit digital numbers")
    shot_noise: float = Field(0.6, ge=0, description="shot noise std at full scale is sqrt(shot_noise*255) DN")
    chroma_denoise_px: float = Field(
        2.0,
        ge=0,
        le=20,
        description="std of the ISP's chroma smoothing, px at 640 wide (scaled with width; 0 = none): colour noise "
        "is smoothed, luma grain kept, as a camera's noise reduction does",
    )
    exposure_time_ms: float = Field(8.0, ge=0, description="exposure time: motion blur = speed x exposure")
    glare_probability: float = Field(0.03, ge=0, le=1, description="chance per frame of a sun/lamp glare blob")
    jpeg: bool = Field(False, description="publish /camera/color/image_raw/compressed (jpeg) instead of raw rgb8")
    jpeg_quality: int = Field(90, ge=10, le=100)
    labelled_glare: float = Field(
        0.0,
        ge=0,
        le=1,
        description="mechanism check, off by default: chance that a LABELLED frame (every "
        "label_every-th) gets large saturated glare patches over soil and plants alike, while its label image "
        "keeps the true class underneath. Only labelled frames are ever affected, so a temporal model can recover "
        "the class from the frames before. Contract: a patch pixel is exactly (255, 255, 255) in the published raw "
        "rgb8 image (with jpeg on, compression blurs that), so 'affected pixel' = R == G == B == 255 from the image "
        "alone; with glare_probability = 0 and labelled_glare = 0 the ordinary rendering leaves essentially no "
        "plant pixel saturated in all three channels (tests/test_simulate_render.py measures it). Drawn from a "
        "stream of its own: switching it on changes nothing but the patches",
    )
    labelled_glare_min_coverage: float = Field(
        0.15,
        gt=0,
        lt=1,
        description="smallest fraction of the image a labelled frame's glare patches cover",
    )
    labelled_glare_max_coverage: float = Field(
        0.30,
        gt=0,
        lt=1,
        description="largest fraction; each affected frame draws its coverage uniformly between the two",
    )

    cast_shadows: float = Field(
        1.0,
        ge=0,
        le=1,
        description="sun strength of hard cast shadows: 0 = off (diffuse daylight: sky light 0.35, sun 0.65, no "
        "shadow rays), 1 = sunny, matched to real SB20 frames (sky light 0.065: shadowed soil ~0.2x the lit soil's "
        "L*). Each pixel's sun ray is traced through the scene (plants shade soil and each other), the robot's body "
        "and its wheel, so the shadow moves with the robot. Per preset when not given: field 1 (SB20 was recorded "
        "in sun), glasshouse 0 (BUP20's diffuse light)",
    )
    sun_direction: tuple[float, float, float] | None = Field(
        None,
        description="direction towards the sun in the world frame (x along the rows, z up), any length; "
        "null = drawn per recording (field: sun_elevation_deg and sun_azimuth_deg)",
    )
    sun_elevation_deg: tuple[float, float] = Field(
        (45.0, 60.0),
        description="field sun elevation range, drawn uniformly per recording (SB20: mid-May mornings near Bonn, "
        "~45-58 deg)",
    )
    sun_azimuth_deg: tuple[float, float] = Field(
        (265.0, 325.0),
        description="field sun azimuth range relative to the driving direction (0 = ahead, 90 = the robot's left, "
        "270 = its right), drawn uniformly per recording; mirrored when the wheel is on the left. The default puts "
        "the sun on the wheel's side, a little behind: the wheel's and the body's shadows reach into the frame as "
        "in SB20's sunny session (15-19 % of the soil there; this range gives ~11-36 %, mean ~22 %, by the shadow "
        "geometry alone)",
    )

    @field_validator("sun_elevation_deg", "sun_azimuth_deg", mode="before")
    @classmethod
    def _range_list(cls, value: Any) -> Any:
        return tuple(value) if isinstance(value, list) else value  # YAML gives lists

    @field_validator("sun_elevation_deg")
    @classmethod
    def _elevations(cls, value: tuple[float, float]) -> tuple[float, float]:
        if not (5.0 <= value[0] <= value[1] <= 90.0):
            raise ValueError(f"colour.sun_elevation_deg {list(value)} must be [low, high] with 5 <= low <= high <= 90")
        return value

    @field_validator("sun_azimuth_deg")
    @classmethod
    def _azimuths(cls, value: tuple[float, float]) -> tuple[float, float]:
        if not (value[0] <= value[1] <= value[0] + 360.0):
            raise ValueError(f"colour.sun_azimuth_deg {list(value)} must be [low, high] with low <= high <= low + 360")
        return value

    @field_validator("sun_direction", mode="before")
    @classmethod
    def _sun_list(cls, value: Any) -> Any:
        return tuple(value) if isinstance(value, list) else value  # YAML gives lists

    @field_validator("sun_direction")
    @classmethod
    def _sun(cls, value: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        if value is None:
            return value
        v = np.asarray(value, np.float64)
        if not np.all(np.isfinite(v)) or np.linalg.norm(v) < 1e-9:
            raise ValueError(f"colour.sun_direction {list(value)} is not a direction: give 3 finite numbers, not all 0")
        if v[2] / np.linalg.norm(v) < 0.05:
            raise ValueError(
                f"colour.sun_direction {list(value)} puts the sun at or below the horizon (z must be > 0: it "
                "points towards the sun, z up)"
            )
        return value

    @model_validator(mode="after")
    def _check_coverage(self) -> ColourNoise:
        _ordered(self, "colour", "labelled_glare_min_coverage", "labelled_glare_max_coverage")
        return self


#: The nuisances a study can switch on one at a time (``simulate.variant``); ``clean`` switches every one off. They are
#: the raw store's affected flags (data_schema.raw.AFFECTED_BITS); tests check that the two agree.
NUISANCES = ("shadow", "robot", "blur", "exposure", "glare")
Variant = Literal["clean", "shadow", "robot", "blur", "exposure", "glare"]


class GlareNuisance(_Strict):
    """Saturated glare patches (sun on wet leaves, a lamp in view) on random frames, labelled ones included."""

    probability: float = Field(0.0, ge=0, le=1, description="chance per frame of saturated glare patches")
    min_coverage: float = Field(0.15, gt=0, lt=1, description="smallest fraction of the image the patches cover")
    max_coverage: float = Field(0.30, gt=0, lt=1, description="largest fraction (drawn uniformly in between)")

    @model_validator(mode="after")
    def _coverage(self) -> GlareNuisance:
        _ordered(self, "nuisances.glare", "min_coverage", "max_coverage")
        return self


class BlurBurst(_Strict):
    """A vibration or speed spike: a few frames smeared much more than the robot's motion alone would."""

    probability: float = Field(0.0, ge=0, le=1, description="chance per frame that a burst starts")
    frames: int = Field(3, ge=1, le=100, description="frames a burst lasts")
    min_px: float = Field(10.0, ge=0, description="shortest extra blur streak, pixels at 640 wide (scaled with width)")
    max_px: float = Field(30.0, ge=0, description="longest extra blur streak (drawn uniformly, random direction)")

    @model_validator(mode="after")
    def _lengths(self) -> BlurBurst:
        _ordered(self, "nuisances.blur", "min_px", "max_px")
        return self


class ExposureJump(_Strict):
    """Auto-exposure hunting: the exposure jumps by one or two stops for a few frames (clouds passing, a row end)."""

    probability: float = Field(0.0, ge=0, le=1, description="chance per frame that a jump starts")
    frames: int = Field(4, ge=1, le=100, description="frames a jump lasts")
    min_stops: float = Field(1.0, ge=0, le=6, description="smallest jump, photographic stops (sign drawn at random)")
    max_stops: float = Field(2.0, ge=0, le=6, description="largest jump")

    @model_validator(mode="after")
    def _stops(self) -> ExposureJump:
        _ordered(self, "nuisances.exposure", "min_stops", "max_stops")
        return self


class RobotParts(_Strict):
    """The robot's wheel in view, as in SB20 frames: the inner sidewall of a tyre standing on the soil beside the
    nadir camera, at the image's right (or left) edge in its lower half, static in the image (the camera is rigidly
    mounted) and casting its shadow in sun. Published as the robot mask (``/camera/robot_mask``); extract sets its
    label pixels to ignore, as the published layout's ``robot_mask.png`` does."""

    enabled: bool = Field(
        True, description="put a wheel in view; per preset when not given: field on (SB20), glasshouse off (BUP20)"
    )
    side: Literal["right", "left"] = Field("right", description="the image edge the wheel shows at (SB20: right)")
    reach: float = Field(
        0.08,
        gt=0,
        le=0.4,
        description="how far the tyre reaches into the image where it touches the soil, as a fraction of the image "
        "width (the wall's contact point); more would hide the crop row under the camera",
    )
    radius_m: float = Field(0.3, gt=0.05, le=0.8, description="tyre radius, m (a field robot's ~0.6 m wheel)")
    width_m: float = Field(0.15, gt=0.01, le=0.6, description="tyre width, m: the shadow's thickness")


class Nuisances(_Strict):
    """Field nuisances beyond the camera's own noise, each with a per-pixel "affected" mask published on
    ``/ground_truth/affected`` (bit flags, :data:`data_schema.raw.AFFECTED_BITS`) on every frame whenever one is on,
    so scoring needs no colour tricks. Cast shadows are ``colour.cast_shadows``. Each nuisance draws from its own
    random stream: switching one on changes nothing else in the recording (a clean and a corrupted data set of the
    same seed show the same scenes, motion and sensor noise)."""

    glare: GlareNuisance = GlareNuisance()
    blur: BlurBurst = BlurBurst()
    exposure: ExposureJump = ExposureJump()
    robot: RobotParts = RobotParts()


class DepthNoise(_Strict):
    """Depth nuisances of an active-stereo sensor (RealSense D435i, aligned to the colour image).

    Stereo measures disparity d = f b / z, so every matching error is a disparity error: the depth error
    grows with z^2 and is quantised in disparity steps, not in millimetres. Block matching aggregates
    over a window of several pixels, so neighbouring errors are correlated ("blobs" a window wide).
    The noise is therefore drawn in disparity space as a mix of a low-pass filtered Gaussian field
    (correlated share) and white noise, then quantised to sub-pixel disparity steps, then rounded to the
    published millimetres.

    Where the defaults come from (``benchmarks/fit_depth_noise.py`` prints real vs simulated figures):
    the correlation length and correlated share are fitted to the real Kinect v1 frames in
    shared/data/real (tum_fr1_rpy, 7scenes_redkitchen, rtabmap_rgbd, tum_single_frame): the plane-fit
    residuals on 15x15 px patches have a within-patch autocorrelation of 0.55-0.63 at 1 px, 0.36 at
    2 px, 0.2 at 3 px, ~0 at 5 px, which the same estimator on the simulator's model reproduces best
    with 85 % of the variance correlated over 5 px (grid search over 0.7-0.9 x 3-8 px). These transfer:
    both are 640x480 block-matching sensors with 7-9 px windows. The growth with range is the physics'
    z^2; the real residual std grows as z^1.4-1.8 by the same estimator (texture and geometry add a
    floor at short range), the simulated one as z^2.0. The amplitude and the
    disparity step do not transfer (a Kinect v1 has a 75 mm baseline, 580 px focal length, 1/8 px steps)
    and come from the D435i: 50 mm baseline, ~430 px focal length at 848x480, ~0.08 px sub-pixel RMS
    (Intel's depth-quality white paper) -> ~2.5 mm at 1 m in good texture.
    """

    sigma_at_1m: float = Field(
        0.0025,
        ge=0,
        description="depth noise std at 1 m, in metres; scales with z^2 (a disparity error). D435i: 0.08 px "
        "sub-pixel RMS / (f b ~ 21 px m) at 848x480 is ~3.7 mm, ~2.5 mm at 1280x720; 2.5 mm chosen",
    )
    correlated_share: float = Field(
        0.85,
        ge=0,
        le=1,
        description="share of the noise variance that is spatially correlated (the rest is white, per pixel). "
        "Fitted with correlation_px to the real Kinect v1 residuals' autocorrelation (benchmarks/fit_depth_noise.py)",
    )
    correlation_px: float = Field(
        5.0,
        gt=0,
        le=50,
        description="1/e length of the correlated noise's autocorrelation, in pixels of a 640-wide image "
        "(scaled with the published width: a smaller image is a resampled sensor image). A stereo matching "
        "window is 7-9 px; fitted with correlated_share to the real Kinect v1 residuals (best: 5 px)",
    )
    baseline_m: float = Field(0.050, gt=0, description="stereo baseline, m (D435i: 50 mm)")
    stereo_focal_px: float = Field(
        430.0,
        gt=0,
        description="focal length of the depth imagers in their native pixels (D435i at 848x480: ~430)",
    )
    disparity_step_px: float = Field(
        1.0 / 16.0,
        ge=0,
        description="sub-pixel disparity quantum (0 = none). With f b ~ 21.5 px m, 1/16 px is a depth step of "
        "~2.9 mm at 1 m and ~26 mm at 3 m (the same steps as the real Kinect v1 data show, whose 1/8 px at "
        "f b = 43.5 px m gives 2.9 mm at 1 m)",
    )
    flying_pixels: float = Field(
        0.5,
        ge=0,
        le=1,
        description="chance that a pixel at a depth edge which is not lost reads a mixed depth, a random blend of "
        "the foreground and background depths around it (the matching window straddles both surfaces), as real "
        "sensors do instead of a clean edge",
    )
    min_range: float = Field(0.28, gt=0, description="closer readings are lost (D435i min-Z at 848x480 ~0.28 m)")
    max_range: float = Field(3.0, gt=0, description="farther readings are lost")
    edge_holes: float = Field(0.6, ge=0, le=1, description="chance a pixel at a depth edge (> 3 cm jump) is lost")
    dark_dropout: float = Field(0.25, ge=0, le=1, description="chance a pixel on a dark surface is lost")
    dark_albedo: float = Field(
        0.05,
        ge=0,
        le=1,
        description="visible albedo below which a surface counts as dark. Low, because the IR projector sees "
        "foliage bright (NIR reflectance ~0.5) even where it is dark green: only wet soil or black plastic drop out",
    )
    random_dropout: float = Field(0.002, ge=0, le=1, description="isolated missing pixels")

    @property
    def focal_baseline(self) -> float:
        """f b in px m: disparity (px) = f b / z."""
        return self.stereo_focal_px * self.baseline_m


class SyncError(_Strict):
    """Clock errors between the camera's streams and the robot's: never zero on a real robot.

    The colour image's true capture time is the reference. Ground truth (``/ground_truth/odom``) is
    published on the camera's clock, so interpolating it at a colour stamp gives the true pose of the
    base at that colour frame's true time; wheel odometry and IMU keep the robot's clock.
    """

    colour_depth_offset_ms: float = Field(
        8.0,
        ge=-100,
        le=100,
        description="the depth image shows the scene this much later than the colour image it is published with "
        "(negative: earlier); its stamp still matches the colour stamp within 1 ms, so the offset is invisible "
        "in the bag. Unsynchronised D435i colour and depth imagers are up to half a frame apart (+-16 ms at "
        "30 fps, mean |offset| ~8 ms); the real TUM fr1 Kinect pairs are 9-17 ms apart (median 14 ms)",
    )
    camera_odom_offset_ms: float = Field(
        25.0,
        ge=0,
        le=200,
        description="camera stamps (colour, depth, CameraInfo, labels) lag the robot's clock (odometry, IMU) by "
        "this much: the driver stamps a frame when it arrives over USB after exposure and readout (tens of ms), "
        "not at mid-exposure. Not negative in this model: a stamp is taken after the exposure",
    )


class CalibrationError(_Strict):
    """Error of the published calibration: the renderer uses the true mount and intrinsics, the bag
    publishes perturbed ones (tf_static, CameraInfo), as a real calibration is never exact.

    Drawn once per recording from its own seeded stream, with exactly the configured magnitudes and
    random directions (axis, translation direction, sign of the focal error, principal-point shift).
    """

    mount_rotation_deg: float = Field(
        1.0,
        ge=0,
        le=20,
        description="angle of the rotation between published and true camera mount, degrees "
        "(a hand-measured or CAD mount is good to ~1 deg)",
    )
    mount_translation_m: float = Field(
        0.01,
        ge=0,
        le=0.5,
        description="distance between published and true camera optical centre, m (~1 cm by tape)",
    )
    focal_error: float = Field(
        0.005,
        ge=0,
        lt=0.5,
        description="relative error of the published fx and fy (same sign for both); factory "
        "RealSense calibrations are good to ~0.5 %",
    )
    principal_point_error: float = Field(
        0.005,
        ge=0,
        lt=0.5,
        description="distance of the published principal point from the true one, as a "
        "fraction of the image width (0.005 = 3.2 px at 640)",
    )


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
    """What grows in front of the glasshouse camera (the field's growth stage is :class:`FieldParams`)."""

    fruit_per_plant: float = Field(3.0, ge=0, description="mean fruit per pepper plant (glasshouse)")
    clutter: float = Field(1.0, ge=0, description="relative amount of fruit-like clutter: tape, clips (glasshouse)")


class FieldParams(_Strict):
    """The field's growth stage: how much of the ground is plant, and how big the plants are.

    SB20 was recorded early in the season: small beet rosettes in rows and smaller weeds on bare soil, 3-8 % of a
    frame plant (reference-notes.md). The simulator derives the crop spacing in the row and the weed density from
    the cover, the sizes and the measured top-view fill of its plants (``field.py``), so that the cover is the
    parameter a user reasons about; ``croptrail simulate`` reports the class balance it rendered.
    """

    cover: float = Field(
        0.04,
        gt=0,
        lt=1,
        description="share of the ground covered by plants seen from above, crop and weeds, as the labels count it "
        "(0.04: ~6 % of a frame by excess green, which also counts leaf-edge pixels; SB20 frames 2.6-7.7 % by that "
        "measure)",
    )
    weed_share: float = Field(0.3, ge=0, lt=1, description="share of the plant cover that is weeds")
    crop_radius_m: float = Field(
        0.045, gt=0, description="reach of a beet rosette's outer leaves, m (SB20: rosettes 5-12 cm across)"
    )
    weed_radius_m: float = Field(
        0.025, gt=0, description="reach of a weed's leaves or blades, m (smaller than the crop)"
    )
    row_spacing: float = Field(0.5, gt=0, description="distance between crop rows, m (sugar beet: 45-50 cm)")
    reddish_weeds: float = Field(
        0.25, ge=0, le=1, description="share of broadleaf weeds with reddish leaves (amaranth-like; SB20 shows some)"
    )


#: Sun and wheel per preset, applied where the params leave them out (SimulateConfig._preset_defaults).
PRESET_NUISANCES: dict[str, dict[str, float | bool]] = {
    "field": {"cast_shadows": 1.0, "robot": True},  # SB20: sunny sessions, a wheel at the right edge
    "glasshouse": {"cast_shadows": 0.0, "robot": False},  # BUP20: diffuse glasshouse light, no robot in view
}

PRESET_DEFAULTS: dict[str, dict[str, float]] = {
    # SB20-like: field robot on soil at 0.4 m/s; wheels slip on loose soil.
    "field": {"speed": 0.4, "camera_height": 0.9, "scale_error": 0.03, "slip_rate": 0.15, "slip_magnitude": 0.35},
    # BUP20-like: pipe-rail trolley at 0.2 m/s; steel wheels on rails barely slip.
    "glasshouse": {"speed": 0.2, "camera_height": 1.0, "scale_error": 0.01, "slip_rate": 0.02, "slip_magnitude": 0.1},
}


class SimulateConfig(_Strict):
    """``croptrail simulate``: synthetic robot recordings written as real bags."""

    preset: Preset = option("field", "scene preset: field (SB20-like) or glasshouse (BUP20-like)", metavar="PRESET")
    out: str = option("data/bags", "output folder of bags, one per recording", metavar="PATH", layout="bags")
    format: BagFormat = option("ros1", "bag format: ros1, mcap or sqlite3", metavar="FORMAT")
    recordings: int = option(7, "number of recordings (bags)", ge=1, le=1000)
    duration: float = option(12.0, "seconds per recording", gt=0)
    width: int = option(320, "image width (multiple of 16); 320x240: the default data set's CPU size")
    height: int = option(240, "image height (multiple of 16)")
    fps: float = option(15.0, "camera rate in Hz")
    seed: int = option(0, "seed of every random choice")
    speed: float | None = option(None, "robot speed in m/s", show_default="per preset: field 0.4, glasshouse 0.2")
    camera_height: float | None = Field(
        None, gt=0, description="camera mount height above the ground, m (preset default)"
    )
    horizontal_fov_deg: float = Field(69.0, gt=10, lt=170, description="D435i colour HFOV")
    stamp_jitter_ms: float = Field(1.5, ge=0, description="std of camera stamp jitter")
    drop_probability: float = Field(0.0, ge=0, lt=1, description="chance a camera frame is dropped")
    label_every: int = Field(6, ge=1, description="labels are published on every k-th frame")
    preview: str | None = option(
        None, "write a contact sheet PNG of a few frames here", metavar="PATH", show_default="none"
    )
    colour: ColourNoise = ColourNoise()
    depth: DepthNoise = DepthNoise()
    sync: SyncError = SyncError()
    calibration: CalibrationError = CalibrationError()
    odometry: OdometryNoise = OdometryNoise()
    imu: ImuNoise = ImuNoise()
    scene: SceneParams = SceneParams()
    field: FieldParams = FieldParams()
    nuisances: Nuisances = Nuisances()
    variant: Variant | None = option(
        None,
        "one nuisance only, for a study's data sets: shadow, robot, blur, exposure or glare keeps that nuisance as "
        "params simulate.nuisances / colour.cast_shadows configure it and switches the others off (cast shadows "
        "included); clean switches all off; not set = every nuisance as configured",
        metavar="NUISANCE",
        show_default="every nuisance as configured",
    )

    @model_validator(mode="before")
    @classmethod
    def _preset_defaults(cls, data: Any) -> Any:
        """Fill the keys that default per preset (SB20 in sun with its wheel in view, BUP20 in diffuse glasshouse
        light without one) where the params leave them out."""
        if not isinstance(data, dict) or data.get("preset", "field") not in PRESET_NUISANCES:
            return data
        defaults = PRESET_NUISANCES[data.get("preset", "field")]
        data = dict(data)
        colour = data.get("colour", {})
        if isinstance(colour, dict) and colour.get("cast_shadows") is None:
            data["colour"] = {**colour, "cast_shadows": defaults["cast_shadows"]}
        nuisances = data.get("nuisances", {})
        if isinstance(nuisances, dict):
            robot = nuisances.get("robot", {})
            if isinstance(robot, dict) and robot.get("enabled") is None:
                data["nuisances"] = {**nuisances, "robot": {**robot, "enabled": defaults["robot"]}}
        return data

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
        if self.preset == "field":
            self._check_plants_fit()
        return self

    def ground_footprint_m(self) -> tuple[float, float]:
        """Width and height of the ground a nadir camera sees, m (flat ground at the camera height)."""
        half_width = self.preset_value("camera_height") * np.tan(np.radians(self.horizontal_fov_deg) / 2)
        return 2 * half_width, 2 * half_width * self.height / self.width

    def _check_plants_fit(self) -> None:
        _, short_side = self.ground_footprint_m()
        for key in ("crop_radius_m", "weed_radius_m"):
            radius = getattr(self.field, key)
            if 2 * radius >= short_side:
                raise ValueError(
                    f"field.{key} {radius} m: a plant {2 * radius:.2f} m across cannot fit the image, whose short side "
                    f"sees {short_side:.2f} m of ground (camera height {self.preset_value('camera_height')} m, "
                    f"{self.horizontal_fov_deg} deg HFOV); give a radius below {short_side / 2:.2f} m"
                )

    def effective(self) -> SimulateConfig:
        """This config with ``variant`` applied: the nuisances it switches off set to off (the labelled-glare
        mechanism check, colour.labelled_glare, is not a nuisance of the study and is left as it is)."""
        if self.variant is None:
            return self
        keep = self.variant
        n = self.nuisances
        nuisances = Nuisances(
            glare=n.glare if keep == "glare" else n.glare.model_copy(update={"probability": 0.0}),
            blur=n.blur if keep == "blur" else n.blur.model_copy(update={"probability": 0.0}),
            exposure=n.exposure if keep == "exposure" else n.exposure.model_copy(update={"probability": 0.0}),
            robot=n.robot if keep == "robot" else n.robot.model_copy(update={"enabled": False}),
        )
        colour = self.colour if keep == "shadow" else self.colour.model_copy(update={"cast_shadows": 0.0})
        return self.model_copy(update={"nuisances": nuisances, "colour": colour, "variant": None})

    @property
    def any_nuisance(self) -> bool:
        """Whether any nuisance with an affected mask is on (then every frame publishes one)."""
        n = self.nuisances
        return bool(
            self.colour.cast_shadows > 0
            or n.robot.enabled
            or n.glare.probability > 0
            or n.blur.probability > 0
            or n.exposure.probability > 0
        )

    def preset_value(self, name: str) -> float:
        """A parameter that defaults per preset: the given value, else the preset's default."""
        own = getattr(self, name, None)
        if own is None:
            own = getattr(self.odometry, name, None)
        return float(own if own is not None else PRESET_DEFAULTS[self.preset][name])
