"""``croptrail simulate``: synthetic robot recordings written as real bags (the built-in default data)."""

from stages.simulate.config import SimulateConfig
from stages.simulate.errors import SimulateError
from stages.simulate.run import SimulationSummary, run

Config = SimulateConfig

__all__ = ["Config", "SimulateConfig", "SimulateError", "SimulationSummary", "run"]
