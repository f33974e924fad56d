"""croptrail extract: robot bags -> raw.zarr."""

from stages.extract.config import ExtractConfig
from stages.extract.errors import DecodeError, ExtractError
from stages.extract.run import list_topics, run

Config = ExtractConfig

__all__ = ["Config", "DecodeError", "ExtractConfig", "ExtractError", "list_topics", "run"]
