"""Parameters of ``croptrail refine``: one pydantic model per concern, each default next to its meaning.

The defaults were measured on the simulator's presets (``benchmarks/bench_refine.py``); where a value
comes from a sensor or from the paper, the comment says so.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from stages.options import option

#: Per-pair estimators. The first three are Open3D's tensor ``rgbd_odometry_multi_scale`` losses, the
#: last two Open3D's tensor ICP on clouds made from the depth images.
Method = Literal["hybrid", "intensity", "point_to_plane", "icp_point_to_plane", "colored_icp"]
ICP_METHODS = ("icp_point_to_plane", "colored_icp")
#: Methods that use the colour image (a blank frame cannot be registered by them).
PHOTOMETRIC_METHODS = ("hybrid", "intensity", "colored_icp")


class _Strict(BaseModel):
    # allow_inf_nan=False: an infinite noise, range or timeout is no setting (it turned covariances into NaN)
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


class IcpConfig(_Strict):
    """Point clouds for the ICP methods and for the ICP polish of the odometry methods."""

    block: int = Field(
        4,
        ge=1,
        le=16,
        description=(
            "clouds from depth block-averaged over block x block pixels (denoised; normals from grid neighbours); "
            "4: ~19k points at 640x480"
        ),
    )
    source_voxel: float = Field(
        0.0, ge=0, description=("ICP source: the cloud thinned to one point per voxel (m); 0 = use source_step")
    )
    source_step: int = Field(
        2,
        ge=1,
        le=8,
        description=(
            "the ICP source takes every k-th grid point per axis (cost ~ source points; 3: ~25 % faster, but 2 mm "
            "instead of 0.4 mm on a real Kinect frame)"
        ),
    )
    max_correspondence: float = Field(0.02, gt=0, description="ICP correspondence distance, m")
    iterations: int = Field(15, ge=1, le=500)
    relative_change: float = Field(1e-6, gt=0, description="ICP stops when fitness and RMSE change less than this")


class GateConfig(_Strict):
    """Which estimates enter the factor graph. The graph's robust kernel handles moderate outliers; this
    pre-filter only drops gross failures, with bounds taken from the prior's noise model, not fixed constants."""

    min_fitness: float = Field(
        0.3,
        ge=0,
        le=1,
        description=("least fraction of the source's depth samples that must land on matching target depth"),
    )
    inlier_depth: float = Field(0.03, gt=0, description="|z_projected - z_target| below this counts as a match, m")
    depth_sigma: float = Field(
        0.004, gt=0, description=("depth residual scale of the gate's cost, m (D435i noise ~2 mm at 1 m)")
    )
    intensity_sigma: float = Field(0.03, gt=0, description="grey residual scale of the gate's cost (0..1 grey)")
    cost_tolerance: float = Field(
        0.02,
        ge=-1,
        le=1,
        description=(
            "accept only if cost(estimate) <= (1 + tolerance) cost(prior): a tie (prior already within ~0.5 mm) "
            "goes to the estimate"
        ),
    )
    prior_tail: float = Field(
        1e-9,
        gt=0,
        lt=0.5,
        description=(
            "an estimate further from the prior than the prior's noise model allows with this tail probability "
            "(chi-square, 6 dof, on the Mahalanobis distance) is a gross failure (a jump) and is left out"
        ),
    )
    stride: int = Field(4, ge=1, le=32, description="pixel stride of the gate's residuals (full resolution)")
    geometric_retry: bool = Field(
        True,
        description=(
            "a rejected estimate gets a second, geometry-only try (ICP from the prior): glare and exposure jumps "
            "mislead the photometric term"
        ),
    )


class WheelNoise(_Strict):
    """The wheel odometry's noise per pair when its messages carry no meaningful covariance (1-sigma).

    Defaults are deliberately generous (a skid-steer field robot on loose soil, or a handheld camera's
    made-up prior): too tight a prior makes the gate reject good estimates; too loose only lets the
    RGB-D factors decide, which is what they are for.
    """

    use_message_covariance: bool = Field(
        True,
        description=("use the odometry messages' twist covariance where it is meaningful (finite, not all zeros, PSD)"),
    )
    translation_floor: float = Field(0.002, ge=0, description="m per pair, whatever the motion")
    translation_per_m: float = Field(0.08, ge=0, description="along-track error per metre travelled (scale, slip)")
    translation_per_s: float = Field(0.01, ge=0, description="along-track error per second (creep, slip in turns), m/s")
    lateral_ratio: float = Field(0.5, ge=0, description="lateral error as a fraction of the along-track error")
    unobserved_translation_per_m: float = Field(
        0.1, ge=0, description=("height error per metre: planar odometry does not observe it (bumps, tilt)")
    )
    sync_error_s: float = Field(
        0.03,
        ge=0,
        description=(
            "camera-odometry time offset the stamps may carry, s (drivers stamp frames on arrival; tens of ms): "
            "adds speed x offset along the track and turn rate x offset in yaw"
        ),
    )
    rotation_floor_deg: float = Field(0.05, ge=0, description="deg per pair, whatever the motion")
    rotation_fraction: float = Field(0.1, ge=0, description="yaw error as a fraction of the turned angle (scrub)")
    rotation_per_m_deg: float = Field(2.0, ge=0, description="yaw error per metre travelled, deg")
    rotation_per_s_deg: float = Field(0.5, ge=0, description="yaw error per second, deg/s")
    unobserved_rotation_per_m_deg: float = Field(
        3.0, ge=0, description=("roll/pitch error per metre: planar odometry does not observe them, deg")
    )


class InputChecks(_Strict):
    """Per-frame checks before any estimation: frames that fail them fall back with status 'input'."""

    min_valid_depth: float = Field(0.05, ge=0, le=1, description="least fraction of pixels with depth in range")
    min_texture: float = Field(
        0.004, ge=0, description=("least mean |grey gradient| (0..1 per pixel) for the photometric methods")
    )


class ImuConfig(_Strict):
    """Gyro-integrated rotation per pair: a rotation factor of the graph, the prior's rotation, and a cross-check."""

    enabled: bool = True
    prior: bool = Field(True, description="use the gyro rotation with the wheel translation as prior and fallback")
    factor: bool = Field(True, description="add the gyro rotation of every consecutive pair to the factor graph")
    bias_deg_per_s: float = Field(
        0.15, ge=0, description=("uncompensated gyro bias, deg/s (BMI055: ~0.1-0.2 deg/s after start-up)")
    )
    random_walk_deg_per_sqrt_s: float = Field(0.02, ge=0, description="angle random walk, deg/sqrt(s)")
    sigma_floor_deg: float = Field(0.02, ge=0, description="rotation sigma floor per pair, deg")
    max_disagreement_deg: float = Field(
        0.5, gt=0, description=("flag pairs whose refined rotation differs more from the gyro's")
    )


class KissIcpConfig(_Strict):
    """kiss-icp 1.3 cross-check, with the short-range settings RGB-D clouds need (stack-notes.md)."""

    enabled: bool = option(True, "run the kiss-icp cross-check", flag="--kiss-icp")
    voxel_size: float = Field(0.03, gt=0, description="m; KISSConfig leaves it None (TypeError)")
    max_range: float = Field(3.5, gt=0, description="m; the LiDAR default 100 m aborts on RGB-D clouds")
    min_range: float = Field(0.1, ge=0, description="m")
    initial_threshold: float = Field(0.05, gt=0, description="m; the LiDAR default 2.0 aborts on RGB-D clouds")
    min_motion_th: float = Field(0.005, gt=0, description="m")
    deskew: bool = Field(False, description="RGB-D frames are global-shutter snapshots: nothing to deskew")
    wheel_prediction: bool = Field(
        True,
        description=(
            "predict each frame from the wheel prior instead of kiss-icp's constant velocity (its Python pipeline "
            "predicts last_pose @ last_delta; croptrail sets last_delta to the wheel's camera motion)"
        ),
    )
    tracking_ratio: float = Field(
        0.5,
        gt=0,
        description=(
            "kiss-icp counts as not tracking when its median per-pair motion differs from the refined one by more "
            "than this fraction of the median motion per pair; its disagreements then flag no pair"
        ),
    )
    stride: int = Field(8, ge=1, le=32, description="pixel stride of the clouds handed to kiss-icp (8: ~4.8k points)")
    timeout_s: float = Field(1800.0, gt=0, description="the subprocess is killed after this long")
    disagreement: float = Field(
        0.03,
        gt=0,
        description=(
            "flag pairs whose kiss-icp translation differs more, m (kiss-icp itself is off by ~1-15 mm per pair "
            "on these RGB-D clouds)"
        ),
    )
    disagreement_deg: float = Field(1.0, gt=0, description="flag pairs whose kiss-icp rotation differs more, deg")


class GraphConfig(_Strict):
    """How the frame pairs become a trajectory: a GTSAM factor graph (wheel, gyro and RGB-D factors), or a chain."""

    fusion: Literal["factor_graph", "chain"] = Field(
        "factor_graph",
        description=(
            "factor_graph: wheel between-factors, gyro rotation factors and robust RGB-D factors over consecutive "
            "and gap pairs, optimised by Levenberg-Marquardt; chain = accepted consecutive estimates composed, "
            "the prior where none was accepted"
        ),
    )
    gaps: list[int] | None = Field(None, description="frame gaps of the extra edges (default: [delta_max]); [] = none")
    gap_stride: int = Field(2, ge=1, description="a gap edge from every k-th frame")
    robust: Literal["cauchy", "huber", "none"] = Field(
        "cauchy",
        description=("robust kernel of the RGB-D factors: an estimate that disagrees with the rest is down-weighted"),
    )
    robust_k: float = Field(3.0, gt=0, description="kernel width in whitened units (sigmas)")
    effective_samples: float = Field(
        100.0,
        gt=0,
        description=(
            "the RGB-D information matrix is scaled as if the residuals were this many independent samples: real "
            "depth noise is spatially correlated (blobs of a stereo window) and biased at edges, so the ~10^5 "
            "pixels of a pair are worth far fewer independent measurements"
        ),
    )
    min_sigma_translation: float = Field(0.0005, gt=0, description="an RGB-D factor is never trusted beyond this, m")
    min_sigma_rotation_deg: float = Field(0.02, gt=0, description="an RGB-D factor is never trusted beyond this, deg")
    downweighted: float = Field(
        0.1,
        gt=0,
        lt=1,
        description=(
            "an RGB-D factor whose robust weight ends below this counts as rejected by the graph (status 'pruned')"
        ),
    )
    max_iterations: int = Field(100, ge=1, description="Levenberg-Marquardt iterations")


class RefineConfig(_Strict):
    """``croptrail refine``: raw.zarr -> poses.zarr (+ reports/refine)."""

    raw: str = option("data/raw.zarr", "input raw.zarr (croptrail extract)", metavar="PATH", store="read", layout="raw")
    out: str = option("data/poses.zarr", "output poses.zarr", metavar="PATH", store="write", layout="poses")
    report: str | None = option(
        "reports/refine",
        "report folder: refine.json, TUM files, PNG plots; null = none",
        metavar="PATH",
        layout="reports/refine",
    )
    method: Method = option(
        "hybrid",
        "camera-motion estimator: hybrid, intensity or point_to_plane (Open3D RGB-D odometry), icp_point_to_plane or "
        "colored_icp (ICP on depth clouds)",
    )
    polish: bool = Field(True, description="refine odometry results by point-to-plane ICP on depth clouds")
    downscale: int = option(
        4,
        "image downscale of the RGB-D odometry stage (1 = full resolution); the ICP polish brings back the precision",
        ge=1,
        le=8,
    )
    depth_min: float = Field(0.1, ge=0, description="closer depth is ignored, m")
    depth_trunc: float = Field(3.0, gt=0, description="farther depth is ignored, m (D435i: noisy beyond ~3 m)")
    depth_edge: float = Field(
        0.01,
        gt=0,
        description=(
            "a downscaled block whose readings span more (m) is a depth edge and is left out: mixed leaf/soil "
            "depth biases the motion along the rows"
        ),
    )
    flying_pixel_jump: float = Field(
        0.04,
        ge=0,
        description=(
            "readings whose 3x3 neighbourhood spans more than this fraction of their range are mixed pixels at a "
            "depth edge and are dropped (0 = keep all); real Kinect/RealSense borders are full of them"
        ),
    )
    depth_noise: float = Field(
        0.002,
        ge=0,
        description=("depth noise std at 1 m, m, growing with z^2 (D435i ~2 mm); a block may span 3 sigma of it"),
    )
    iterations: list[int] = Field(
        [10, 5],
        min_length=1,
        max_length=6,
        description="coarse odometry (at 1/downscale) iterations per pyramid level, coarse to fine",
    )
    fine_iterations: list[int] = Field(
        [3, 2],
        max_length=4,
        description=(
            "full-resolution odometry after the coarse stage converged: iterations per level of a pyramid ending at "
            "full resolution, coarse to fine ([] = none); wide baselines and real depth need the full-resolution "
            "levels, the coarse stage gives them their basin"
        ),
    )
    starts: list[Literal["prior", "constant_velocity", "identity", "chain"]] = Field(
        ["prior", "constant_velocity", "identity", "chain"],
        min_length=1,
        description=(
            "initial guesses of the coarse stage; the one whose result explains the images best (gate cost) "
            "goes on to the fine stage. constant_velocity: the previous pair's estimate; chain (gap pairs): the "
            "accepted consecutive estimates composed"
        ),
    )
    depth_outlier_trunc: float = Field(0.07, gt=0, description="Open3D odometry: depth association cut-off, m")
    depth_huber_delta: float = Field(0.05, gt=0, description="Open3D odometry: Huber delta of the depth term, m")
    intensity_huber_delta: float = Field(0.1, gt=0, description="Open3D odometry: Huber delta of the intensity term")
    delta_max: int = option(6, "largest frame gap the sequences use (paper: 6)", ge=1, le=30)
    chunk_frames: int = Field(24, ge=2, description="source frames per parallel job")
    icp: IcpConfig = IcpConfig()
    gate: GateConfig = GateConfig()
    checks: InputChecks = InputChecks()
    wheel_noise: WheelNoise = WheelNoise()
    imu: ImuConfig = ImuConfig()
    kiss_icp: KissIcpConfig = KissIcpConfig()
    graph: GraphConfig = GraphConfig()

    @model_validator(mode="after")
    def _check(self) -> RefineConfig:
        if self.depth_min >= self.depth_trunc:
            raise ValueError(f"depth_min ({self.depth_min} m) must be below depth_trunc ({self.depth_trunc} m)")
        if any(k < 1 for k in self.iterations):
            raise ValueError("iterations must be positive per pyramid level")
        if self.graph.fusion == "chain" and self.graph.gaps:
            raise ValueError(
                f"graph.gaps {self.graph.gaps} needs graph.fusion: factor_graph (a chain uses consecutive "
                "pairs only); drop graph.gaps or use the factor graph"
            )
        if any(k < 1 for k in self.fine_iterations):
            raise ValueError("fine_iterations must be positive per pyramid level")
        if len(set(self.starts)) != len(self.starts):
            raise ValueError(f"starts holds duplicates: {self.starts}")
        for gap in self.gap_list:
            if not 2 <= gap <= self.delta_max:
                raise ValueError(f"graph.gaps holds {gap}; gap edges must lie in [2, delta_max={self.delta_max}]")
        return self

    @property
    def gap_list(self) -> list[int]:
        """Frame gaps of the extra edges (consecutive edges are always made)."""
        if self.graph.fusion == "chain":
            return []
        gaps = [self.delta_max] if self.graph.gaps is None else self.graph.gaps
        return sorted({g for g in gaps if g > 1})
