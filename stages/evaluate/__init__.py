"""croptrail evaluate: trained folders -> the paper's Tables I-III, per-class IoU, qualitative panels, DVC metrics.

The scores and the paired bootstrap (``class_iou``, ``scores``, ``resample_counts``, ``percentile_interval``) are
public: the study measures with the same implementation.
"""

from stages.evaluate.config import PAPER_EXPERIMENTS, EvaluateConfig
from stages.evaluate.errors import EvaluateError
from stages.evaluate.run import EvaluateSummary, run
from stages.evaluate.tables import (
    METRIC,
    Bootstrap,
    Estimate,
    Evaluation,
    Tables,
    Unit,
    class_iou,
    percentile_interval,
    resample_counts,
    scores,
)

Config = EvaluateConfig

__all__ = [
    "METRIC",
    "PAPER_EXPERIMENTS",
    "Bootstrap",
    "Config",
    "Estimate",
    "EvaluateConfig",
    "EvaluateError",
    "EvaluateSummary",
    "Evaluation",
    "Tables",
    "Unit",
    "class_iou",
    "percentile_interval",
    "resample_counts",
    "run",
    "scores",
]
