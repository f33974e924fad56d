"""croptrail train: raw + sequences (+ registration) -> a trained UNet, DeepLabV3, T-/ST-GRU or T-/ST-Atte folder."""

from stages.train.artifacts import load_trained, read_meta
from stages.train.config import TrainConfig, default_out
from stages.train.errors import TrainError
from stages.train.experiments import Experiment, forward, parse_experiment
from stages.train.run import TrainSummary, run

Config = TrainConfig

__all__ = [
    "Config",
    "Experiment",
    "TrainConfig",
    "TrainError",
    "TrainSummary",
    "default_out",
    "forward",
    "load_trained",
    "parse_experiment",
    "read_meta",
    "run",
]
