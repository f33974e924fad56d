"""croptrail evaluate: trained folders -> the paper's Tables I-III, per-class IoU, qualitative panels, DVC metrics.

The scores and the intervals live in the shared scoring core (:mod:`models.trained.scoring`), which evaluate, the
study and predict use alike; they are re-exported here for code that imported them from evaluate.
"""

from models.trained.scoring import (
    METRIC,
    Estimate,
    Evaluation,
    ImageBootstrap,
    SeedBlockBootstrap,
    Unit,
    class_iou,
    percentile_interval,
    resample_counts,
    scores,
)
from stages.evaluate.config import PAPER_EXPERIMENTS, EvaluateConfig
from stages.evaluate.errors import EvaluateError
from stages.evaluate.run import EvaluateSummary, run
from stages.evaluate.tables import Tables

Config = EvaluateConfig

__all__ = [
    "METRIC",
    "PAPER_EXPERIMENTS",
    "ImageBootstrap",
    "SeedBlockBootstrap",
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
