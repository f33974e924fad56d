"""One simulated recording, end to end: motion -> scene -> per-frame rendering and sensors -> one bag.

Runs inside an executor worker: it receives only a picklable :class:`RecordingJob` and rebuilds its
scene from the seed, so recordings are independent and reproducible however they are scheduled.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from data_schema.geometry import compose, invert, make_pose, project, transform_points
from stages.simulate import nuisances
from stages.simulate.bagwriter import BagWriter, RosMessages, bag_path
from stages.simulate.config import SimulateConfig
from stages.simulate.motion import (
    Calibration,
    GroundTruth,
    ImuSamples,
    WheelOdometry,
    camera_extrinsics,
    camera_stamps,
    intrinsics,
    perturbed_calibration,
    simulate_imu,
    simulate_wheel_odometry,
)
from stages.simulate.render import CylinderOccluder, Occluder, cast_shadow, render, reproject_depth, shade
from stages.simulate.scene import CLASS_NAMES, Scene, build_scene
from stages.simulate.sensors import (
    ColourState,
    advance_colour_state,
    colour_sensor,
    depth_sensor,
    saturated_glare,
)

TOPICS = {
    "color": "/camera/color/image_raw",
    "color_compressed": "/camera/color/image_raw/compressed",
    "depth": "/camera/aligned_depth_to_color/image_raw",
    "camera_info": "/camera/color/camera_info",
    "tf_static": "/tf_static",
    "odom": "/odom",
    "imu": "/imu/data",
    "ground_truth": "/ground_truth/odom",
    "labels": "/camera/labels",
    "affected": "/ground_truth/affected",
    "robot_mask": "/camera/robot_mask",
}
FRAMES = {
    "world": "world",
    "odom": "odom",
    "base": "base_link",
    "camera_link": "camera_link",
    "optical": "camera_color_optical_frame",
    "imu": "imu_link",
}
#: Recordings start at a fixed epoch (2022-04-22, the SB20 season) so equal seeds give equal bags.
EPOCH_NS = 1_650_600_000 * 1_000_000_000
#: Transport latency between a message's stamp and its arrival in the bag (receive time).
LATENCY_NS = {"image": 30_000_000, "odom": 2_000_000, "imu": 1_000_000}


@dataclass(frozen=True)
class RecordingJob:
    config: SimulateConfig
    index: int
    out_dir: str
    keep_preview_frames: int = 0
    #: Embree threads per render: 0 = all cores (one recording at a time), 1 inside a pool of workers.
    render_threads: int = 0


@dataclass
class RecordingResult:
    name: str
    path: str
    frames: int
    labelled: int
    duration_s: float
    slip_fraction: float
    wheel_drift_m: float
    preview: list[dict[str, NDArray[Any]]]
    #: labelled frames that got saturated glare patches (``colour.labelled_glare``)
    glare_frames: int = 0
    #: frames each nuisance of ``simulate.nuisances`` (and cast shadows) touched
    nuisance_frames: dict[str, int] | None = None
    #: what the bag does not say: the true K and T_base_camera and the time offsets (JSON-ready lists)
    truth: dict[str, Any] | None = None
    #: share of the labelled frames' pixels per class name, and under the robot mask ("robot")
    class_shares: dict[str, float] | None = None


def recording_name(config: SimulateConfig, index: int) -> str:
    return f"{config.preset}_{config.seed:04d}_{index:03d}"


def _random_streams(config: SimulateConfig, index: int) -> list[np.random.Generator]:
    """Independent generators for motion, scene, sensors, timing, calibration error and the mechanism
    check's glare: changing one nuisance parameter never reshuffles the scene, switching
    ``colour.labelled_glare`` on changes nothing but the patches, and each recording of a seed differs
    from the others. (``spawn(6)`` yields the same first four children as ``spawn(4)`` did.)"""
    seeds = np.random.SeedSequence([config.seed, index, 0 if config.preset == "field" else 1]).spawn(8)
    return [np.random.default_rng(s) for s in seeds]


def recording_scene(config: SimulateConfig, index: int) -> Scene:
    """The scene of one recording, exactly as the simulator builds it (tests re-project into it)."""
    scene_rng = _random_streams(config, index)[1]
    return build_scene(
        config.preset, config.scene, config.field, config.preset_value("speed") * config.duration + 0.5, scene_rng
    )


def recording_ground_truth(config: SimulateConfig, index: int) -> GroundTruth:
    return GroundTruth.draw(config.preset, config.preset_value("speed"), _random_streams(config, index)[0])


def recording_calibration(config: SimulateConfig, index: int) -> Calibration:
    """True and published calibration of one recording, exactly as the simulator draws them."""
    K = intrinsics(config.width, config.height, config.horizontal_fov_deg)
    tf = camera_extrinsics(config.preset, config.preset_value("camera_height"))
    return perturbed_calibration(K, tf, config.calibration, config.width, _random_streams(config, index)[4])


@dataclass(frozen=True)
class _Streams:
    """The recording's independent random streams (:func:`_random_streams`), by what draws from them."""

    motion: np.random.Generator
    scene: np.random.Generator
    sensor: np.random.Generator
    timing: np.random.Generator
    calibration: np.random.Generator
    glare: np.random.Generator
    schedule: np.random.Generator
    patch: np.random.Generator


@dataclass(frozen=True)
class _Setup:
    """Everything drawn before the first frame: motion, sensors' timing, scene, calibration, nuisances, light."""

    config: SimulateConfig
    rng: _Streams
    gt: GroundTruth
    wheel: WheelOdometry
    imu: ImuSamples
    stamps: NDArray[np.float64]
    scene: Scene
    K: NDArray[np.float64]
    tf: dict[str, NDArray[np.float64]]
    calibration: Calibration
    t0: int
    camera_offset_ns: int  # the camera's clock runs late by the camera-odometry offset (ground truth is on it too)
    depth_offset_s: float
    plan: list[nuisances.FrameNuisances]
    light: NDArray[np.float64]
    in_view: nuisances.Wheel | None


@dataclass(frozen=True)
class _Frame:
    """One simulated camera frame as written to the bag, with what the nuisances did to it."""

    rgb: NDArray[np.uint8]
    depth_mm: NDArray[np.uint16]
    label: NDArray[np.uint8]
    affected: NDArray[np.uint8]
    labelled: bool
    hits: dict[str, bool]  # which nuisances touched it


#: The nuisances whose frames a recording counts (RecordingResult.nuisance_frames).
NUISANCE_NAMES = ("shadow", "robot", "blur", "exposure", "glare")


@dataclass
class _Tally:
    """What the recording's summary counts over its frames."""

    classes: int
    labelled: int = 0
    glare_frames: int = 0
    touched: dict[str, int] = field(default_factory=lambda: dict.fromkeys(NUISANCE_NAMES, 0))
    preview: list[dict[str, NDArray[Any]]] = field(default_factory=list)
    label_counts: NDArray[np.int64] = field(init=False)  # the classes, then the robot

    def __post_init__(self) -> None:
        self.label_counts = np.zeros(self.classes + 1, np.int64)

    def add(self, frame: _Frame, k: int, in_view: nuisances.Wheel | None, keep_preview: bool) -> None:
        for nuisance, hit in frame.hits.items():
            self.touched[nuisance] += int(hit)
        self.labelled += int(frame.labelled)
        if frame.labelled:
            seen = frame.label[~in_view.mask] if in_view is not None else frame.label.ravel()
            self.label_counts[: self.classes] += np.bincount(seen, minlength=self.classes)[: self.classes]
            self.label_counts[-1] += 0 if in_view is None else int(in_view.mask.sum())
        if keep_preview:
            self.preview.append(
                {
                    "rgb": frame.rgb,
                    "depth": frame.depth_mm,
                    "label": frame.label,
                    "affected": frame.affected,
                    "frame": np.array(k),
                    "labelled": np.array(frame.labelled),
                }
            )


def simulate_recording(job: RecordingJob) -> RecordingResult:
    """One recording: draw its world, then render, corrupt and write each frame between the small messages that
    were received before it, in receive-time order."""
    setup = _prepare(job)
    config = setup.config
    name = recording_name(config, job.index)
    path = bag_path(Path(job.out_dir), name, config.format)
    messages = RosMessages(config.format)
    preview_at = (
        set(np.linspace(0, len(setup.stamps) - 1, job.keep_preview_frames).astype(int))
        if job.keep_preview_frames
        else set()
    )
    tally = _Tally(classes=len(CLASS_NAMES[config.preset]))
    with BagWriter(path, config.format, messages) as bag:
        _write_header(bag, messages, setup)
        small = _small_messages(
            messages, setup.gt, setup.wheel, setup.imu, config, setup.t0, setup.tf["T_base_imu"], setup.camera_offset_ns
        )
        colour_state = _settled_colour_state(setup)
        previous_t = 0.0
        for k, t in enumerate(setup.stamps):  # t: the colour frame's true capture time on the robot's clock
            stamp_ns = setup.t0 + int(round(t * 1e9)) + setup.camera_offset_ns
            receive_ns = stamp_ns + LATENCY_NS["image"]
            for topic, rx, msg in _pop_until(small, receive_ns):
                bag.write(topic, rx, msg)
            colour_state = advance_colour_state(colour_state, config.colour, t - previous_t, setup.rng.sensor)
            previous_t = t
            frame = _simulate_frame(setup, job, k, float(t), colour_state)
            if frame.labelled and setup.rng.glare.random() < config.colour.labelled_glare:
                rgb, _ = saturated_glare(frame.rgb, frame.label, _labelled_glare_coverage(config), setup.rng.glare)
                frame = replace(frame, rgb=rgb)
                tally.glare_frames += 1
            _write_camera_frame(bag, messages, setup, frame, stamp_ns, receive_ns)
            tally.add(frame, k, setup.in_view, k in preview_at)
        for topic, rx, msg in _pop_until(small, None):
            bag.write(topic, rx, msg)
    return _result(setup, name, path, tally)


def _prepare(job: RecordingJob) -> _Setup:
    """Draw everything a recording needs before its first frame, each from its own stream, in a fixed order."""
    config = job.config.effective()
    rng = _Streams(*_random_streams(config, job.index))
    speed = config.preset_value("speed")
    gt = GroundTruth.draw(config.preset, speed, rng.motion)
    wheel = simulate_wheel_odometry(gt, config, config.duration, rng.motion)
    imu = simulate_imu(gt, config, config.duration, rng.motion)
    stamps = camera_stamps(config, config.duration, rng.timing)
    scene = build_scene(config.preset, config.scene, config.field, speed * config.duration + 0.5, rng.scene)
    K = intrinsics(config.width, config.height, config.horizontal_fov_deg)
    tf = camera_extrinsics(config.preset, config.preset_value("camera_height"))
    calibration = perturbed_calibration(K, tf, config.calibration, config.width, rng.calibration)
    plan = nuisances.schedule(config.nuisances, len(stamps), config.width, rng.schedule)
    light = _light_direction(config, rng.scene)  # drawn even when given: the later draws stay the same
    if config.colour.sun_direction is not None:
        light = np.asarray(config.colour.sun_direction, np.float64) / np.linalg.norm(config.colour.sun_direction)
    in_view = None
    if config.nuisances.robot.enabled:
        sun_base = gt.pose(np.array([0.0]))[0][:3, :3].T @ light
        in_view = nuisances.wheel(
            K, tf["T_base_camera"], config.width, config.height, config.nuisances.robot, sun_base, _light_levels(config)
        )
    return _Setup(
        config=config,
        rng=rng,
        gt=gt,
        wheel=wheel,
        imu=imu,
        stamps=stamps,
        scene=scene,
        K=K,
        tf=tf,
        calibration=calibration,
        t0=EPOCH_NS + job.index * 3_600 * 1_000_000_000,
        camera_offset_ns=int(round(config.sync.camera_odom_offset_ms * 1e6)),
        depth_offset_s=config.sync.colour_depth_offset_ms * 1e-3,
        plan=plan,
        light=light,
        in_view=in_view,
    )


def _labelled_glare_coverage(config: SimulateConfig) -> tuple[float, float]:
    return (config.colour.labelled_glare_min_coverage, config.colour.labelled_glare_max_coverage)


def _write_header(bag: BagWriter, messages: RosMessages, setup: _Setup) -> None:
    """Topics, the static transforms and, with the robot in view, its latched mask (it holds for the recording)."""
    _add_topics(bag, setup.config)
    _write_static(bag, messages, setup.calibration.tf_published, setup.t0)
    if setup.in_view is not None:
        mask_image = (setup.in_view.mask * np.uint8(255)).astype(np.uint8)
        bag.write(
            TOPICS["robot_mask"],
            setup.t0,
            messages.image(setup.t0, FRAMES["optical"], mask_image, "mono8", TOPICS["robot_mask"]),
        )


def _settled_colour_state(setup: _Setup) -> ColourState:
    """The camera's colour pipeline at the first frame; in the field, auto-exposure has settled on the day's light."""
    state = ColourState.initial(setup.config.colour, setup.rng.sensor)
    if setup.config.preset == "field":
        state = replace(state, exposure=state.exposure + _sun_exposure(setup.config, setup.light))
    return state


def _simulate_frame(setup: _Setup, job: RecordingJob, k: int, t: float, colour_state: ColourState) -> _Frame:
    """Render frame ``k`` at capture time ``t``, light it, put the robot in view, apply this frame's nuisances and
    the colour and depth sensors, and mark what the nuisances changed."""
    config, tf, K, in_view = setup.config, setup.tf, setup.K, setup.in_view
    T_world_base = setup.gt.pose(np.array([t]))[0]
    T_world_camera = compose(T_world_base, tf["T_base_camera"])
    frame = render(setup.scene, T_world_camera, K, config.width, config.height, nthreads=job.render_threads)
    blur = _blur_vector(setup.gt, tf["T_base_camera"], K, t, config.colour.exposure_time_ms * 1e-3, frame.depth)
    radiance, shadow = _sunlit(
        setup.scene, frame, K, T_world_camera, T_world_base, setup.light, config, setup.rng.sensor, job, in_view
    )
    label = frame.label
    if in_view is not None:  # the wheel hides the scene; an annotator would call it background
        radiance = np.where(in_view.mask[..., None], in_view.radiance, radiance)
        label = np.where(in_view.mask, np.uint8(0), label).astype(np.uint8)
        frame = replace(
            frame,
            depth=np.where(in_view.mask, in_view.depth_m, frame.depth).astype(np.float32),
            albedo=np.where(in_view.mask[..., None], in_view.radiance, frame.albedo).astype(np.float32),
        )
    now = setup.plan[k]
    if now.blurred:
        blur = (blur[0] + now.blur_px[0], blur[1] + now.blur_px[1])
    exposed = replace(colour_state, exposure=colour_state.exposure + now.exposure_log)
    rgb = colour_sensor(radiance, exposed, config.colour, blur, setup.rng.sensor)
    glare_mask = None
    if now.glare:
        rgb, glare_mask = nuisances.glare(rgb, label, config.nuisances, setup.rng.patch)
    affected = nuisances.affected_mask(
        None if shadow is None else shadow & ~in_view.mask if in_view is not None else shadow,
        None if in_view is None else in_view.mask,
        nuisances.smeared(label, blur) if now.blurred else None,
        now.exposure_log != 0.0,
        glare_mask,
        label.shape,
    )
    depth_view, albedo_view = frame.depth, frame.albedo
    if setup.depth_offset_s != 0.0:  # the depth imagers exposed a few ms off the colour imager
        T_world_depth = compose(setup.gt.pose(np.array([t + setup.depth_offset_s]))[0], tf["T_base_camera"])
        depth_view, albedo_view = reproject_depth(
            frame.depth, frame.albedo, K, compose(invert(T_world_depth), T_world_camera)
        )
    depth_mm = depth_sensor(depth_view, albedo_view, config.depth, setup.rng.sensor)
    hits = {
        "shadow": shadow is not None and bool(shadow.any()),
        "robot": in_view is not None,
        "blur": now.blurred,
        "exposure": now.exposure_log != 0.0,
        "glare": now.glare,
    }
    return _Frame(rgb, depth_mm, label, affected, k % config.label_every == 0, hits)


def _write_camera_frame(
    bag: BagWriter, messages: RosMessages, setup: _Setup, frame: _Frame, stamp_ns: int, receive_ns: int
) -> None:
    """The frame's colour, depth, camera info and (labelled) label; with nuisances on, the affected mask too."""
    _write_frame(
        bag,
        messages,
        setup.config,
        setup.calibration.K_published,
        stamp_ns,
        receive_ns,
        frame.rgb,
        frame.depth_mm,
        frame.label if frame.labelled else None,
        setup.rng.sensor,
    )
    if setup.config.any_nuisance:  # the ground truth of what the nuisances changed, on every frame
        bag.write(
            TOPICS["affected"],
            receive_ns + 4_000_000,
            messages.image(stamp_ns, FRAMES["optical"], frame.affected, "mono8", TOPICS["affected"]),
        )


def _result(setup: _Setup, name: str, path: Path, tally: _Tally) -> RecordingResult:
    config, gt, wheel, calibration = setup.config, setup.gt, setup.wheel, setup.calibration
    true_end = compose(invert(gt.pose(np.array([0.0]))[0]), gt.pose(np.array([wheel.t[-1]]))[0])
    drift = float(np.linalg.norm(wheel.pose[-1][:3, 3] - true_end[:3, 3]))
    return RecordingResult(
        name=name,
        path=str(path),
        frames=len(setup.stamps),
        labelled=tally.labelled,
        duration_s=config.duration,
        slip_fraction=float(wheel.slipping.mean()),
        wheel_drift_m=drift,
        preview=tally.preview,
        glare_frames=tally.glare_frames,
        nuisance_frames=tally.touched,
        truth={
            "K": calibration.K.tolist(),
            "T_base_camera": calibration.tf["T_base_camera"].tolist(),
            "K_published": calibration.K_published.tolist(),
            "T_base_camera_published": calibration.tf_published["T_base_camera"].tolist(),
            "colour_depth_offset_s": setup.depth_offset_s,
            "camera_odom_offset_s": setup.camera_offset_ns * 1e-9,
        },
        class_shares=dict(
            zip(
                [*CLASS_NAMES[config.preset], "robot"],
                (tally.label_counts / max(1, tally.label_counts.sum())).tolist(),
                strict=True,
            )
        ),
    )


def _add_topics(bag: BagWriter, config: SimulateConfig) -> None:
    if config.colour.jpeg:
        bag.add_topic(TOPICS["color_compressed"], "sensor_msgs/msg/CompressedImage")
    else:
        bag.add_topic(TOPICS["color"], "sensor_msgs/msg/Image")
    bag.add_topic(TOPICS["depth"], "sensor_msgs/msg/Image")
    bag.add_topic(TOPICS["camera_info"], "sensor_msgs/msg/CameraInfo")
    bag.add_topic(TOPICS["labels"], "sensor_msgs/msg/Image")
    if config.any_nuisance:
        bag.add_topic(TOPICS["affected"], "sensor_msgs/msg/Image")
    if config.nuisances.robot.enabled:
        bag.add_topic(TOPICS["robot_mask"], "sensor_msgs/msg/Image", latched=True)
    bag.add_topic(TOPICS["tf_static"], "tf2_msgs/msg/TFMessage", latched=True)
    bag.add_topic(TOPICS["odom"], "nav_msgs/msg/Odometry")
    bag.add_topic(TOPICS["imu"], "sensor_msgs/msg/Imu")
    bag.add_topic(TOPICS["ground_truth"], "nav_msgs/msg/Odometry")


def _write_static(bag: BagWriter, m: RosMessages, tf: dict[str, NDArray[np.float64]], t0: int) -> None:
    transforms = [
        m.transform_stamped(t0, FRAMES["base"], FRAMES["camera_link"], tf["T_base_link_camera_link"]),
        m.transform_stamped(t0, FRAMES["camera_link"], FRAMES["optical"], tf["T_camera_link_optical"]),
        m.transform_stamped(t0, FRAMES["base"], FRAMES["imu"], tf["T_base_imu"]),
    ]
    bag.write(TOPICS["tf_static"], t0, m.tf_message(transforms))


def _small_messages(
    m: RosMessages,
    gt: GroundTruth,
    wheel: WheelOdometry,
    imu: ImuSamples,
    config: SimulateConfig,
    t0: int,
    T_base_imu: NDArray[np.float64],
    camera_offset_ns: int,
) -> list[tuple[int, int, str, Any]]:
    """Odometry, ground truth and IMU as a receive-time heap, merged into the image stream as it is written.

    Odometry and IMU are stamped on the robot's clock; ground truth on the camera's (``camera_offset_ns``
    later), so that interpolating it at a colour stamp gives the base's true pose at that frame's true
    capture time: the evaluation reference stays exact whatever the camera-odometry offset."""
    items: list[tuple[int, int, str, Any]] = []
    pose_cov = np.diag([1e-3, 1e-3, 1e6, 1e6, 1e6, 1e-3])  # planar odometry: z, roll, pitch unknown
    twist_cov = np.diag([1e-4, 1e-4, 1e6, 1e6, 1e6, 1e-4])
    gt_poses = gt.pose(wheel.t)
    gt_twist = gt.body_twist(wheel.t)
    for k, t in enumerate(wheel.t):
        stamp = t0 + int(round(t * 1e9))
        odom = m.odometry(stamp, FRAMES["odom"], FRAMES["base"], wheel.pose[k], wheel.twist[k], pose_cov, twist_cov)
        items.append((stamp + LATENCY_NS["odom"], len(items), TOPICS["odom"], odom))
        # Ground truth as an RTK/motion-capture system would give it: T_world_base in the scene's world frame.
        truth = m.odometry(
            stamp + camera_offset_ns,
            FRAMES["world"],
            FRAMES["base"],
            gt_poses[k],
            gt_twist[k],
            np.zeros((6, 6)),
            np.zeros((6, 6)),
        )
        items.append((stamp + camera_offset_ns + LATENCY_NS["odom"], len(items), TOPICS["ground_truth"], truth))
    gyro_var, accel_var = config.imu.gyro_noise**2, config.imu.accel_noise**2
    R_imu = T_base_imu[:3, :3].T
    for k, t in enumerate(imu.t):
        stamp = t0 + int(round(t * 1e9))
        msg = m.imu(
            stamp,
            FRAMES["imu"],
            R_imu @ imu.angular_velocity[k],
            R_imu @ imu.linear_acceleration[k],
            gyro_var,
            accel_var,
        )
        items.append((stamp + LATENCY_NS["imu"], len(items), TOPICS["imu"], msg))
    heapq.heapify(items)
    return items


def _pop_until(heap: list[tuple[int, int, str, Any]], receive_ns: int | None) -> Iterator[tuple[str, int, Any]]:
    while heap and (receive_ns is None or heap[0][0] <= receive_ns):
        rx, _, topic, msg = heapq.heappop(heap)
        yield topic, rx, msg


def _write_frame(
    bag: BagWriter,
    m: RosMessages,
    config: SimulateConfig,
    K: NDArray[np.float64],
    stamp_ns: int,
    receive_ns: int,
    rgb: NDArray[np.uint8],
    depth_mm: NDArray[np.uint16],
    label: NDArray[np.uint8] | None,
    rng: np.random.Generator,
) -> None:
    optical = FRAMES["optical"]
    bag.write(TOPICS["camera_info"], receive_ns, m.camera_info(stamp_ns, optical, K, config.width, config.height))
    if config.colour.jpeg:
        ok, payload = cv2.imencode(
            ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, config.colour.jpeg_quality]
        )
        assert ok
        bag.write(
            TOPICS["color_compressed"],
            receive_ns,
            m.compressed_image(stamp_ns, optical, payload.tobytes(), "rgb8; jpeg compressed bgr8"),
        )
    else:
        bag.write(TOPICS["color"], receive_ns, m.image(stamp_ns, optical, rgb, "rgb8"))
    # Depth is stamped with the colour frame it is paired with (up to ~1 ms apart), whatever
    # SyncError.colour_depth_offset_ms shifted its content by: the bag cannot tell.
    depth_stamp = stamp_ns + int(rng.integers(0, 1_000_000))
    bag.write(TOPICS["depth"], receive_ns + 2_000_000, m.image(depth_stamp, optical, depth_mm, "16UC1"))
    if label is not None:
        bag.write(TOPICS["labels"], receive_ns + 3_000_000, m.image(stamp_ns, optical, label, "mono8"))


#: The robot's body in base_link (centre, half extents; metres): what shades the ground in view on a sunny day. The
#: field robot's chassis spans the bed above the nadir camera (0.35 m ahead of base_link at 0.9 m), like BoniRob.
ROBOT_BODY: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "field": ((-0.3, 0.0, 1.25), (0.45, 0.45, 0.1)),
    "glasshouse": ((0.0, 0.0, 0.8), (0.5, 0.35, 0.3)),
}
#: Sky (ambient) and sun (direct) light at colour.cast_shadows 0 and 1; in between linearly. Real sunny SB20 soil in
#: shadow is ~0.2x the lit soil's L* (Y ~0.05x): sky 0.065 against sun 1.08 on flat ground at ~45 deg elevation.
AMBIENT = (0.35, 0.065)
DIRECT = (0.65, 1.08)


def _light_levels(config: SimulateConfig) -> tuple[float, float]:
    """(ambient, direct) light at the configured sun strength."""
    strength = config.colour.cast_shadows
    return AMBIENT[0] + strength * (AMBIENT[1] - AMBIENT[0]), DIRECT[0] + strength * (DIRECT[1] - DIRECT[0])


def _sunlit(
    scene: Scene,
    frame: Any,
    K: NDArray[np.float64],
    T_world_camera: NDArray[np.float64],
    T_world_base: NDArray[np.float64],
    light: NDArray[np.float64],
    config: SimulateConfig,
    rng: np.random.Generator,
    job: RecordingJob,
    wheel: nuisances.Wheel | None,
) -> tuple[NDArray[np.float32], NDArray[np.bool_] | None]:
    """Shaded radiance and the cast-shadow mask (None without cast shadows); with colour.cast_shadows > 0, hard
    shadows of the plants, the robot body and its wheel (which move with the robot, so their shadows lie still in
    the image over new ground each frame) under a stronger sun."""
    if config.colour.cast_shadows <= 0:
        return np.asarray(shade(frame, light, rng=rng), np.float32), None
    centre, half = ROBOT_BODY[config.preset]
    occluders: list[Occluder | CylinderOccluder] = [Occluder(compose(T_world_base, make_pose(np.eye(3), centre)), half)]
    if wheel is not None:
        occluders.append(
            CylinderOccluder(compose(T_world_base, wheel.T_base_wheel), wheel.radius_m, wheel.half_width_m)
        )
    shadow = cast_shadow(scene, frame, K, T_world_camera, light, tuple(occluders), nthreads=job.render_threads)
    ambient, direct = _light_levels(config)
    radiance = np.asarray(shade(frame, light, ambient, rng, diffuse=direct, shadow=shadow), np.float32)
    return radiance, np.asarray(shadow, bool)


def _sun_exposure(config: SimulateConfig, light: NDArray[np.float64]) -> float:
    """Log exposure offset that auto-exposure settles on for the sun's elevation: flat lit ground as bright as under
    the middle of colour.sun_elevation_deg, so a lower sun makes a longer exposure rather than darker soil (the
    camera's AE loop in a real session; its slow wander stays ColourState's random walk)."""
    ambient, direct = _light_levels(config)
    middle = np.radians(np.mean(config.colour.sun_elevation_deg))
    return float(np.log((ambient + direct * np.sin(middle)) / (ambient + direct * max(float(light[2]), 0.05))))


def _light_direction(config: SimulateConfig, rng: np.random.Generator) -> NDArray[np.float64]:
    """Unit vector towards the light: in the field the sun within colour.sun_elevation_deg / sun_azimuth_deg (the
    azimuth mirrored when the wheel is on the left, so that the sun stays on its side), roof lamps in the
    glasshouse."""
    if config.preset == "field":
        elevation = np.radians(rng.uniform(*config.colour.sun_elevation_deg))
        azimuth = np.radians(rng.uniform(*config.colour.sun_azimuth_deg))
        if config.nuisances.robot.side == "left":
            azimuth = -azimuth
    else:
        elevation, azimuth = np.radians(rng.uniform(60, 80)), rng.uniform(0, 2 * np.pi)
    return np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])


def _blur_vector(
    gt: GroundTruth,
    T_base_camera: NDArray[np.float64],
    K: NDArray[np.float64],
    t: float,
    exposure_s: float,
    depth: NDArray[np.float32],
) -> tuple[float, float]:
    """Image motion during the exposure of the scene point on the optical axis (at the median depth)."""
    valid = depth[depth > 0]
    if exposure_s <= 0 or valid.size == 0:
        return (0.0, 0.0)
    point_cam = np.array([0.0, 0.0, float(np.median(valid))])
    start, end = (compose(gt.pose(np.array([s]))[0], T_base_camera) for s in (t, t + exposure_s))
    moved = transform_points(compose(invert(end), start), point_cam[None])[0]
    uv, _ = project(moved[None], K)
    return (float(uv[0, 0] - K[0, 2]), float(uv[0, 1] - K[1, 2]))
