"""The public trained-model API: what a model is, what a trained folder holds, loading it, and what it can take.

Everything a stage that *uses* a trained model needs (evaluate, the study, predict), so that none of them
depends on how ``croptrail train`` works inside:

- identity (:mod:`models.trained.identity`): :data:`DISPLAY`, :func:`is_still`, :func:`is_registered` and
  :func:`forward`, which feeds any of the six models what it takes;
- the folder (:mod:`models.trained.folder`, no torch): file names, :data:`FORMAT`, :func:`read_meta`,
  :func:`seed_folder` and :func:`check_seeds`;
- loading (:mod:`models.trained.load`): :func:`load_trained`, :func:`build_network`, :func:`load_state`,
  :func:`check_input_size`;
- inputs (:mod:`models.trained.inputs`): :func:`network_dataset`, :class:`ToNetworkSize`, :class:`CachedDataset`,
  :func:`check_classes`.

Every failure is a :class:`TrainedModelError` whose message names the folder and what to do.
"""

from models.trained.errors import TrainedModelError
from models.trained.folder import BEST, FORMAT, LAST, MODEL_JSON, check_seeds, read_meta, seed_folder
from models.trained.identity import DISPLAY, forward, is_registered, is_still
from models.trained.inputs import (
    CachedDataset,
    MapDataset,
    ToNetworkSize,
    check_classes,
    network_dataset,
    rgb_resize_of,
)
from models.trained.load import build_network, check_input_size, load_state, load_trained

__all__ = [
    "BEST",
    "DISPLAY",
    "FORMAT",
    "LAST",
    "MODEL_JSON",
    "CachedDataset",
    "MapDataset",
    "ToNetworkSize",
    "TrainedModelError",
    "build_network",
    "check_classes",
    "check_input_size",
    "check_seeds",
    "forward",
    "is_registered",
    "is_still",
    "load_state",
    "load_trained",
    "network_dataset",
    "rgb_resize_of",
    "read_meta",
    "seed_folder",
]
