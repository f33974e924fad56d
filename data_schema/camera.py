"""The camera of a recording: pinhole intrinsics, image size, lens distortion and the extrinsic T_base_camera.

One class for every stage that projects pixels (refine's odometry and alignment checks, register's shift
matrices), built from a raw recording's attributes by :attr:`data_schema.raw.RawRecording.camera`.
Pixel centres are at integer coordinates (docs/architecture.md, Geometry conventions).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Camera:
    """Intrinsics ``K`` (3x3) at full resolution, the image size, distortion coefficients (as recorded; the
    stages use the pinhole model) and the extrinsic ``T_base_camera`` (4x4, the paper's T_e)."""

    K: NDArray[np.float64]
    width: int
    height: int
    T_base_camera: NDArray[np.float64]
    distortion: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))

    def scaled(self, factor: int) -> NDArray[np.float64]:
        """K of the image block-averaged by ``factor`` (pixel centres stay at integer coordinates)."""
        K = self.K.copy()
        K[0, 0] /= factor
        K[1, 1] /= factor
        K[0, 2] = (self.K[0, 2] + 0.5) / factor - 0.5
        K[1, 2] = (self.K[1, 2] + 0.5) / factor - 0.5
        return K

    @property
    def has_distortion(self) -> bool:
        """Whether any distortion coefficient is meaningfully non-zero (the pinhole model is then approximate)."""
        return bool(self.distortion.size and np.abs(self.distortion).max() > 1e-6)
