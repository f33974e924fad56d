"""croptrail register: raw + poses + sequences -> registration.zarr (cached shift matrices Δ and target depth)."""

from stages.register.config import RegisterConfig
from stages.register.errors import RegisterError
from stages.register.run import RegisterSummary, run

Config = RegisterConfig

__all__ = ["Config", "RegisterConfig", "RegisterError", "RegisterSummary", "run"]
