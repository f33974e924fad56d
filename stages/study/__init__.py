"""croptrail study: the registration mechanism check (issue 12, part 5): its own small pipeline, four trainings
(UNet, T-Atte, ST-Atte, ST-Atte with Δ = I), IoU on the glare-affected and all pixels with paired bootstrap
intervals."""

from stages.study.config import ARMS, STEPS, StudyConfig
from stages.study.errors import StudyError
from stages.study.run import StudySummary, check_models, run, write_identity_registration

Config = StudyConfig

__all__ = [
    "ARMS",
    "STEPS",
    "Config",
    "StudyConfig",
    "StudyError",
    "StudySummary",
    "check_models",
    "run",
    "write_identity_registration",
]
