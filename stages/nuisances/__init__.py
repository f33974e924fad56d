"""``croptrail nuisances``: the field-nuisance study's scores. Models trained on clean data and on each
nuisance's data are tested on that nuisance's eval recordings (the same scenes as the clean ones), on all labelled
pixels and on the pixels the nuisance changed, with the two-level intervals of the scoring core. Its data sets and
trainings are the ordinary stages, run by ``studies/nuisances/dvc.yaml``."""

from stages.nuisances.config import NuisancesConfig
from stages.nuisances.errors import NuisancesError
from stages.nuisances.run import NuisancesSummary, run

__all__ = ["NuisancesConfig", "NuisancesError", "NuisancesSummary", "run"]
