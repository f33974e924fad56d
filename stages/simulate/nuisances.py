"""Field nuisances on random frames (issue 26) and the per-pixel mask of what each one changed.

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

from data_schema.raw import AFFECTED_BITS
from stages.simulate.config import Nuisances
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


@dataclass(frozen=True)
class Wheel:
    """The robot's wheel in view: a static disc in a bottom corner, tyre and hub, close to the camera."""

    mask: NDArray[np.bool_]
    radiance: NDArray[np.float32]  # [H, W, 3] linear radiance where mask
    depth_m: NDArray[np.float32]  # [H, W] range where mask


def wheel(width: int, height: int, corner: str, size: float) -> Wheel:
    """A tyre (dark rubber with tread, dusty) around a grey hub, its centre below the image corner so a quarter to
    a third of it shows, at 0.35-0.45 m (inside the depth sensor's range, as a real wheel is)."""
    radius = size * width
    cx = width - 0.25 * radius if corner == "bottom_right" else 0.25 * radius
    cy = height - 0.1 * radius
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    r = np.hypot(xx - cx, yy - cy)
    mask = r <= radius
    theta = np.arctan2(yy - cy, xx - cx)
    tread = 0.8 + 0.2 * (np.cos(theta * 48.0) > 0)
    tyre = np.stack([0.05 * tread, 0.045 * tread, 0.04 * tread], -1)
    dust = np.clip((r / max(radius, 1.0) - 0.75) * 2.0, 0.0, 0.5)[..., None] * np.array([0.20, 0.15, 0.10])
    hub = (r < 0.55 * radius)[..., None] * np.array([0.30, 0.30, 0.32])
    radiance = np.where((r < 0.55 * radius)[..., None], hub, tyre + dust).astype(np.float32)
    depth = (0.35 + 0.1 * np.clip(r / max(radius, 1.0), 0.0, 1.0)).astype(np.float32)
    return Wheel(mask, np.where(mask[..., None], radiance, 0).astype(np.float32), np.where(mask, depth, 0))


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
