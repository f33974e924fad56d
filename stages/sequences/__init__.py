"""croptrail sequences: raw.zarr -> sequences.zarr (N-frame samples ending on labelled frames)."""

from stages.sequences.config import SequencesConfig, SpacingMode, SplitConfig
from stages.sequences.errors import SequencesError
from stages.sequences.run import SequencesSummary, run
from stages.sequences.sampling import draw_frames

Config = SequencesConfig

__all__ = [
    "Config",
    "SequencesConfig",
    "SequencesError",
    "SequencesSummary",
    "SpacingMode",
    "SplitConfig",
    "draw_frames",
    "run",
]
