"""croptrail evaluate: trained folders -> the paper's Tables I-III, per-class IoU, qualitative panels, DVC metrics."""

from stages.evaluate.config import PAPER_EXPERIMENTS, EvaluateConfig
from stages.evaluate.errors import EvaluateError
from stages.evaluate.run import EvaluateSummary, run
from stages.evaluate.tables import Bootstrap, Estimate, Evaluation, Tables, Unit

Config = EvaluateConfig

__all__ = [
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
    "run",
]
