"""croptrail refine: raw.zarr -> poses.zarr (wheel-initialised RGB-D odometry fused with wheel odometry and the
gyro in a GTSAM factor graph) and reports/refine."""

from stages.refine.config import RefineConfig
from stages.refine.errors import RefineError
from stages.refine.run import RecordingOutput, RefineSummary, run

Config = RefineConfig

__all__ = ["Config", "RecordingOutput", "RefineConfig", "RefineError", "RefineSummary", "run"]
