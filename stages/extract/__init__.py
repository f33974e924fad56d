"""croptrail extract: robot bags -> raw.zarr."""

from stages.extract.config import ExtractConfig
from stages.extract.errors import DecodeError, ExtractError
from stages.extract.run import list_topics, list_topics_of, run

Config = ExtractConfig

__all__ = ["Config", "DecodeError", "ExtractConfig", "ExtractError", "list_topics", "list_topics_of", "run"]
