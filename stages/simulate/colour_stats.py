"""Colour statistics of field frames, measured the way reference-notes.md states them for real sunny SB20 frames,
so the simulator can be compared with the real data on the same scale.

The stated method: CIE L* in 0-100; plant = excess green 2G - R - B > 20 (8-bit RGB); soil = every other pixel;
shadow = soil pixels darker than 0.6 x the soil's median L* (cast shadows, the robot wheel); lit soil = the other
soil pixels, where L* and R - B are read (medians); saturated = a pixel with a channel at 255. The real frames'
figures (8 frames of one sunny session) are :data:`REAL_SB20`; :data:`ACCEPTED` is the range the default field
preset is held to (benchmarks/bench_sim_colour.py, tests/test_simulate_field.py).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

#: reference-notes.md, "Real SB20 frames": per-frame ranges over the 8 measured frames, or the one figure given.
REAL_SB20: dict[str, tuple[float, float]] = {
    "plant_cover": (0.026, 0.077),
    "shadow_share": (0.157, 0.192),
    "lit_soil_L_median": (57.0, 59.0),
    "lit_soil_R_minus_B": (5.0, 7.0),
    "soil_L_median": (55.0, 55.0),
    "shadow_L_median": (10.0, 10.0),
    "soil_R": (121.0, 121.0),
    "soil_G": (118.0, 118.0),
    "soil_B": (118.0, 118.0),
    "saturated": (0.0, 0.0),
}

#: What a default simulated field frame must measure (the field-realism acceptance: SB20's ranges, widened for a
#: simulator and a 320x240 image): |R - B| at most 15, the rest within [low, high].
ACCEPTED: dict[str, tuple[float, float]] = {
    "plant_cover": (0.02, 0.10),
    "shadow_share": (0.10, 1.0),
    "lit_soil_L_median": (48.0, 62.0),
    "lit_soil_R_minus_B": (-15.0, 15.0),
}


@dataclass(frozen=True)
class FrameColour:
    plant_cover: float  # share of the image
    shadow_share: float  # share of the soil (non-plant) area
    lit_soil_L_median: float  # soil outside the shadow
    lit_soil_R_minus_B: float  # median R - B of the lit soil, 8-bit: ~0 grey, > 20 brown
    soil_L_median: float
    shadow_L_median: float  # nan without shadow pixels
    soil_R: float  # soil mean RGB
    soil_G: float
    soil_B: float
    saturated: float  # share of the image

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def frame_colour(rgb: NDArray[np.uint8]) -> FrameColour:
    """The statistics of one 8-bit RGB frame ``[H, W, 3]``."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"frame_colour wants an 8-bit RGB image [H, W, 3], got {rgb.dtype} {rgb.shape}")
    r, g, b = (rgb[..., k].astype(np.int16) for k in range(3))
    plant = 2 * g - r - b > 20
    soil = ~plant
    lightness = cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)[..., 0]
    soil_l = lightness[soil]
    median = float(np.median(soil_l)) if soil_l.size else float("nan")
    shadow = soil & (lightness < 0.6 * median)
    lit = soil & ~shadow
    soil_rgb = rgb[soil].astype(np.float64)
    mean = soil_rgb.mean(axis=0) if soil_rgb.size else np.full(3, np.nan)
    return FrameColour(
        plant_cover=float(plant.mean()),
        shadow_share=float(shadow.sum() / max(1, soil.sum())),
        lit_soil_L_median=float(np.median(lightness[lit])) if lit.any() else float("nan"),
        lit_soil_R_minus_B=float(np.median((r - b)[lit])) if lit.any() else float("nan"),
        soil_L_median=median,
        shadow_L_median=float(np.median(lightness[shadow])) if shadow.any() else float("nan"),
        soil_R=float(mean[0]),
        soil_G=float(mean[1]),
        soil_B=float(mean[2]),
        saturated=float((rgb == 255).any(axis=2).mean()),
    )
