"""croptrail train: raw + sequences (+ registration) -> a trained UNet, DeepLabV3, T-/ST-GRU or T-/ST-Atte folder.

Loading a trained folder back, and what a model is, are :mod:`models.trained`'s (evaluate and predict use them).
"""

from stages.train.config import TrainConfig, default_out
from stages.train.errors import TrainError
from stages.train.experiments import Experiment, parse_experiment
from stages.train.run import TrainSummary, run

Config = TrainConfig

__all__ = [
    "Config",
    "Experiment",
    "TrainConfig",
    "TrainError",
    "TrainSummary",
    "default_out",
    "parse_experiment",
    "run",
]
