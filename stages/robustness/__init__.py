"""``croptrail robustness``: trained ST models tested with the registration swapped: Δ from each pose
source, Δ = identity and Δ shuffled between samples, against the T and still-image models of the same matrix."""

from stages.robustness.config import RobustnessConfig
from stages.robustness.errors import RobustnessError
from stages.robustness.run import RobustnessSummary, run

__all__ = ["RobustnessConfig", "RobustnessError", "RobustnessSummary", "run"]
