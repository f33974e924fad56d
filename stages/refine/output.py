"""What refine found for one recording, as a few typed records: run.py fills them, the poses store and the report read
them (a module of its own, so that the report does not import the run that writes it).

The per-pair arrays are the contract's own record, :class:`data_schema.poses.PairQuality`, which
:class:`data_schema.poses.PosesWriter` writes as they are; the fusion outcome is the contract's
:class:`data_schema.poses.FusionInfo`; kiss-icp's run is :class:`stages.refine.kiss.KissResult` with its tracking
verdict beside it. What stays here is what the report alone reads (the estimates before the gate, probes, timing).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from data_schema.camera import Camera
from data_schema.poses import FusionInfo, PairQuality
from stages.refine.kiss import KissResult


@dataclass(frozen=True)
class KissCrossCheck:
    """The kiss-icp cross-check of one recording: its run (None: it did not run) and whether it tracks the motion
    (``tracking``, ``reason`` and the medians it was judged by)."""

    result: KissResult | None
    tracking: dict[str, Any]


@dataclass
class RecordingOutput:
    """Everything refine found for one recording: what goes into poses.zarr (camera, stamps, trajectories, pairs,
    fusion, cross-check, warnings) and what the report measures from (estimates, probes, depth, timing, metrics)."""

    name: str
    camera: Camera
    stamp_ns: NDArray[np.int64]
    trajectories: dict[str, NDArray[np.float64]]
    pairs: PairQuality
    fusion: FusionInfo
    kiss: KissCrossCheck
    prior_kind: str
    estimate: NDArray[np.float64]  # [pair, 4, 4] T_cj_ci the estimator returned, before the gate (NaN: none)
    probes: dict[int, NDArray[np.float32]]
    depth_median: float
    seconds: float
    warnings: list[str]
    metrics: dict[str, Any] = field(default_factory=dict)

    @property
    def reference(self) -> str:
        return "gt" if "gt" in self.trajectories else "refined"
