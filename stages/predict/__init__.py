"""croptrail predict: a trained model over recordings, streaming (one frame in, one label map out, the state carried)
-> predictions.zarr (+ an overlay MCAP for Foxglove, an overlay video); :func:`predict_samples` is the paper's
N-frame sequence mode on sequences.zarr samples, exactly as evaluate predicts them."""

from stages.predict.compare import ModeComparison, compare_modes, write_comparison
from stages.predict.config import PredictConfig
from stages.predict.errors import PredictError
from stages.predict.run import PredictSummary, RecordingPrediction, run
from stages.predict.samples import SamplePredictions, predict_samples

Config = PredictConfig

__all__ = [
    "Config",
    "ModeComparison",
    "PredictConfig",
    "PredictError",
    "PredictSummary",
    "RecordingPrediction",
    "SamplePredictions",
    "compare_modes",
    "predict_samples",
    "run",
    "write_comparison",
]
