"""The robustness stage's error: what is wrong, where, and what to do."""

from data_schema.errors import CroptrailError


class RobustnessError(CroptrailError):
    """The registration test cannot run (a missing or foreign trained folder, a store without a source, ...)."""
