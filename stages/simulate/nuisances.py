"""Field nuisances on random frames and the per-pixel mask of what each one changed.

Real sunny field recordings show more than sensor noise: cast shadows (``render.cast_shadow``), a wheel of the robot
in a corner, frames smeared by a vibration spike, auto-exposure jumps and glare. Each nuisance here is drawn from its
own random stream per recording, decided per frame (labelled frames included, with the same probability as any
other), and reports the pixels it changed as a bit of the frame's *affected* mask (:data:`AFFECTED_BITS`), which the
simulator publishes as ground truth so that a study scores "pixels under the nuisance" without colour tricks.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from data_schema.geometry import make_pose
from data_schema.raw import AFFECTED_BITS
from stages.simulate.config import Nuisances, RobotParts
from stages.simulate.sensors import _line_kernel, saturated_glare

#: Blurred label share below which a pixel counts as smeared across a class boundary.
MIXED_BELOW = 0.95


@dataclass(frozen=True)
class FrameNuisances:
    """What happens to one frame: extra blur (px), an exposure offset (natural-log gain) and whether glare hits it."""

    blur_px: tuple[float, float] = (0.0, 0.0)
    exposure_log: float = 0.0
    glare: bool = False

    @property
    def blurred(self) -> bool:
        return self.blur_px != (0.0, 0.0)


def schedule(config: Nuisances, frames: int, width: int, rng: np.random.Generator) -> list[FrameNuisances]:
    """The nuisances of every frame of a recording, drawn up front in a fixed order (blur bursts, exposure jumps,
    glare), so that one nuisance's parameters never change another's frames."""
    blur = [(0.0, 0.0)] * frames
    exposure = [0.0] * frames
    scale = width / 640.0
    k = 0
    while k < frames:
        starts = rng.random() < config.blur.probability
        length = rng.uniform(config.blur.min_px, config.blur.max_px) * scale
        angle = rng.uniform(0.0, np.pi)
        if starts:
            for j in range(k, min(frames, k + config.blur.frames)):
                blur[j] = (float(length * np.cos(angle)), float(length * np.sin(angle)))
            k += config.blur.frames
        else:
            k += 1
    k = 0
    while k < frames:
        starts = rng.random() < config.exposure.probability
        stops = rng.uniform(config.exposure.min_stops, config.exposure.max_stops) * (1 if rng.random() < 0.5 else -1)
        if starts:
            for j in range(k, min(frames, k + config.exposure.frames)):
                exposure[j] = float(stops * np.log(2.0))
            k += config.exposure.frames
        else:
            k += 1
    glare = rng.random(frames) < config.glare.probability
    return [FrameNuisances(blur[j], exposure[j], bool(glare[j])) for j in range(frames)]


def smeared(label: NDArray[np.uint8], blur_px: tuple[float, float]) -> NDArray[np.bool_]:
    """Pixels whose exposure integrated more than one class: the label blurred with the streak is mixed there."""
    kernel = _line_kernel(*blur_px)
    best = np.zeros(label.shape, np.float32)
    for value in np.unique(label):
        share = cv2.filter2D((label == value).astype(np.float32), -1, kernel, borderType=cv2.BORDER_REFLECT)
        np.maximum(best, share, out=best)
    return np.asarray(best < MIXED_BELOW)


def glare(
    rgb: NDArray[np.uint8], label: NDArray[np.uint8], config: Nuisances, rng: np.random.Generator
) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """Saturated patches on a published frame (the mechanism check's patches, on a random frame)."""
    out, mask = saturated_glare(rgb, label, (config.glare.min_coverage, config.glare.max_coverage), rng)
    return out, np.asarray(mask, bool)


#: Image row (fraction of the height, 0 = top = the robot's front) where the wheel touches the soil: SB20 shows it in
#: the lower half of the frame.
WHEEL_ROW = 0.72
_TYRE, _HUB, _DUST = np.array([0.045, 0.042, 0.04]), np.array([0.30, 0.30, 0.32]), np.array([0.20, 0.19, 0.18])


@dataclass(frozen=True)
class Wheel:
    """The robot's wheel as the camera sees it (static in the image) and as the sun sees it (a cylinder in
    base_link that casts a shadow on the soil and moves with the robot)."""

    mask: NDArray[np.bool_]
    radiance: NDArray[np.float32]  # [H, W, 3] linear radiance where mask
    depth_m: NDArray[np.float32]  # [H, W] range where mask
    T_base_wheel: NDArray[np.float64]  # centre of the tyre, its axle along the local y axis
    radius_m: float
    half_width_m: float


def wheel(
    K: NDArray[np.float64],
    T_base_camera: NDArray[np.float64],
    width: int,
    height: int,
    robot: RobotParts,
    towards_sun_base: NDArray[np.float64],
    light: tuple[float, float],
) -> Wheel:
    """A tyre standing on the soil (z = 0 in base_link) beside the nadir camera, placed so that its inner sidewall
    touches the soil at ``robot.reach`` of the image width from the chosen edge, at :data:`WHEEL_ROW`. The camera
    sees the sidewall (a disc in a vertical plane along the driving direction) obliquely: a dark lens at the image
    edge, widening away from the contact point, as the wheel in SB20 frames. ``light`` is the (ambient, direct)
    strength the scene is shaded with, so the rubber is lit as the soil beside it."""
    R_bc, c = T_base_camera[:3, :3], T_base_camera[:3, 3]
    K_inv = np.linalg.inv(K)
    u = (1.0 - robot.reach) * (width - 1) if robot.side == "right" else robot.reach * (width - 1)
    ray = R_bc @ (K_inv @ np.array([u, WHEEL_ROW * (height - 1), 1.0]))
    if ray[2] >= 0:
        raise ValueError("the robot's wheel needs a camera that looks down at the soil (the field preset's mount)")
    contact = c + (-c[2] / ray[2]) * ray
    inward = float(np.sign(c[1] - contact[1]) or 1.0)  # +y for a wheel on the robot's right
    radius, half = robot.radius_m, robot.width_m / 2
    centre = np.array([contact[0], contact[1] - inward * half, radius])

    vv, uu = np.mgrid[0:height, 0:width].astype(np.float64)
    pixels = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])
    rays_cam = (K_inv @ pixels).T  # z = 1: a ray parameter is the pixel's depth
    rays = rays_cam @ R_bc.T
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(np.abs(rays[:, 1]) > 1e-12, (contact[1] - c[1]) / rays[:, 1], -1.0)
    wall = c + depth[:, None] * rays  # where each ray meets the sidewall's plane
    r = np.hypot(wall[:, 0] - centre[0], wall[:, 2] - radius) / radius
    mask = (depth > 0) & (r <= 1.0) & (wall[:, 2] >= 0)

    ribs = 0.85 + 0.15 * (np.cos(np.arctan2(wall[:, 2] - radius, wall[:, 0] - centre[0]) * 60.0) > 0)
    tyre = _TYRE * ribs[:, None] + np.clip((r - 0.8) * 2.5, 0.0, 0.5)[:, None] * _DUST
    albedo = np.where((r < 0.55)[:, None], _HUB, tyre)
    sun = np.asarray(towards_sun_base, np.float64) / np.linalg.norm(towards_sun_base)
    ambient, direct = light
    radiance = albedo * (ambient + direct * max(0.0, inward * sun[1]))
    shape = (height, width)
    return Wheel(
        mask=mask.reshape(shape),
        radiance=np.where(mask[:, None], radiance, 0.0).reshape(*shape, 3).astype(np.float32),
        depth_m=np.where(mask, depth, 0.0).reshape(shape).astype(np.float32),
        T_base_wheel=make_pose(np.eye(3), centre),
        radius_m=radius,
        half_width_m=half,
    )


def affected_mask(
    shadow: NDArray[np.bool_] | None,
    robot: NDArray[np.bool_] | None,
    blur: NDArray[np.bool_] | None,
    exposure: bool,
    glare_mask: NDArray[np.bool_] | None,
    shape: tuple[int, int],
) -> NDArray[np.uint8]:
    """The frame's affected flags (:data:`AFFECTED_BITS`); an exposure jump affects every pixel of its frame."""
    out = np.zeros(shape, np.uint8)
    for name, mask in (("shadow", shadow), ("robot", robot), ("blur", blur), ("glare", glare_mask)):
        if mask is not None:
            out[mask] |= np.uint8(AFFECTED_BITS[name])
    if exposure:
        out |= np.uint8(AFFECTED_BITS["exposure"])
    return out
