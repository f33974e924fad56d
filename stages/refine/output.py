"""What refine found for one recording, as one record: run.py fills it, the poses store and the report read it (a
module of its own, so that the report does not import the run that writes it)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from data_schema.camera import Camera
from stages.refine.kiss import KissResult


@dataclass
class RecordingOutput:
    """Everything refine found for one recording: what goes into poses.zarr and the report."""

    name: str
    camera: Camera
    stamp_ns: NDArray[np.int64]
    trajectories: dict[str, NDArray[np.float64]]
    edges: NDArray[np.int32]
    status: NDArray[np.uint8]
    flags: NDArray[np.uint8]
    motion: NDArray[np.float64]
    estimate: NDArray[np.float64]
    prior: NDArray[np.float64]
    fitness: NDArray[np.float32]
    rmse: NDArray[np.float32]
    photometric: NDArray[np.float32]
    cost: NDArray[np.float32]
    prior_cost: NDArray[np.float32]
    deviation_t: NDArray[np.float32]
    deviation_r: NDArray[np.float32]
    probes: dict[int, NDArray[np.float32]]
    depth_median: float
    prior_kind: str
    kiss: KissResult | None
    seconds: float
    warnings: list[str]
    metrics: dict[str, Any] = field(default_factory=dict)
    fusion_converged: bool = True
    fusion_message: str = ""
    mahalanobis: NDArray[np.float32] = field(default_factory=lambda: np.zeros(0, np.float32))  # from the prior
    sigma_translation: NDArray[np.float32] = field(
        default_factory=lambda: np.zeros(0, np.float32)
    )  # of the estimate, m
    sigma_rotation_deg: NDArray[np.float32] = field(default_factory=lambda: np.zeros(0, np.float32))
    weight: NDArray[np.float32] = field(default_factory=lambda: np.zeros(0, np.float32))  # robust weight in the graph
    noise_source: str = "params"
    kiss_tracking: dict[str, Any] = field(default_factory=dict)

    @property
    def reference(self) -> str:
        return "gt" if "gt" in self.trajectories else "refined"
