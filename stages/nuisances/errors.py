"""The nuisance study's error: what is wrong, where, and what to do."""

from data_schema.errors import CroptrailError


class NuisancesError(CroptrailError):
    """The study cannot be scored (a missing or foreign trained folder, data sets that do not pair, ...)."""
