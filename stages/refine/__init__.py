"""croptrail refine: raw.zarr -> poses.zarr (wheel-initialised RGB-D odometry, gated) and reports/refine."""

from stages.refine.config import RefineConfig
from stages.refine.errors import RefineError
from stages.refine.run import RecordingOutput, RefineSummary, run

Config = RefineConfig

__all__ = ["Config", "RecordingOutput", "RefineConfig", "RefineError", "RefineSummary", "run"]
