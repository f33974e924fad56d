"""Parameters of ``croptrail nuisances``: which data sets, models and seeds make up the study's arms.

Data set ``<preset>-<variant>`` (variant ``clean`` or a nuisance of :data:`stages.simulate.config.NUISANCES`) holds
``raw.zarr``, ``sequences.zarr`` and ``registration.zarr`` under ``data``; a model trained on it sits at
``checkpoints/<preset>-<variant>/<experiment>/seed<k>``. The arms of a nuisance V: trained clean, tested clean; trained
clean, tested on V; trained on V, tested on V.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from data_schema.raw import AFFECTED_BITS
from models.trained import check_seeds, seed_folder
from models.trained.errors import ExperimentError
from models.trained.experiments import parse_experiment
from stages.options import option

#: The nuisances a study can name: those of the raw store's affected flags (the simulator's nuisances).
STUDY_NUISANCES = tuple(AFFECTED_BITS)
CLEAN = "clean"
Preset = Literal["field", "glasshouse"]


class NuisancesConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    preset: Preset = option("field", "field or glasshouse: metric and data set names", metavar="PRESET")
    presets: list[Preset] = Field(
        default_factory=lambda: list[Preset](["field"]),
        description="presets the study's DVC pipeline runs (its matrix); the command scores one, --preset",
    )
    datasets: list[str] = option(
        [CLEAN, *STUDY_NUISANCES],
        "the study's data sets: clean (required) and the nuisances tested beside it (shadow, robot, blur, exposure, "
        "glare)",
    )
    experiments: list[str] = option(
        ["unet-random", "t-atte-random", "st-atte-random-refined"],
        "experiments of every arm, comma-separated: a still-image baseline, a T model and its ST model",
    )
    seeds: list[int] = Field(default_factory=lambda: [0, 1, 2], description="training seeds of every arm")
    data: str = option("data", "folder of the <preset>-<variant>/ data sets", metavar="PATH")
    checkpoints: str = option("checkpoints", "folder of <preset>-<variant>/<experiment>/seed<k>/", metavar="PATH")
    out: str | None = option(None, "report folder (default reports/<preset>)", metavar="PATH")
    split: str = Field("eval", description="the held-out split every arm is tested on")
    bootstrap: int = Field(1000, ge=100)
    bootstrap_seed: int = Field(0, ge=0)
    confidence: float = Field(0.95, gt=0, lt=1)
    block_frames: int | None = Field(None, ge=1, description="eval resampling unit (default: whole recordings)")
    batch_size: int = Field(8, ge=1, le=256)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    threads: int | None = Field(1, ge=1, description="torch CPU threads (null: torch's choice)")

    @field_validator("datasets")
    @classmethod
    def _datasets(cls, value: list[str]) -> list[str]:
        bad = [v for v in value if v != CLEAN and v not in STUDY_NUISANCES]
        if bad:
            raise ValueError(
                f"nuisances.datasets {bad} are not data sets of the study; choose among {CLEAN}, "
                f"{', '.join(STUDY_NUISANCES)}"
            )
        if len(set(value)) != len(value):
            raise ValueError(f"nuisances.datasets {value} name a data set twice")
        if CLEAN not in value:
            raise ValueError(
                f"nuisances.datasets {value} lacks {CLEAN!r}: every arm is compared with the clean data set"
            )
        return value

    @property
    def variants(self) -> list[str]:
        """The nuisances tested (the data sets other than clean)."""
        return [d for d in self.datasets if d != CLEAN]

    @field_validator("experiments")
    @classmethod
    def _experiments(cls, value: list[str]) -> list[str]:
        for name in value:
            try:
                parse_experiment(name)
            except ExperimentError as exc:  # a params error: pydantic reports ValueErrors against the key
                raise ValueError(str(exc)) from None
        if not value:
            raise ValueError("nuisances.experiments must name at least one experiment")
        return value

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, value: list[int]) -> list[int]:
        check_seeds(value, "nuisances.seeds")
        return value

    def dataset(self, variant: str) -> Path:
        return Path(self.data) / f"{self.preset}-{variant}"

    def folder(self, variant: str, experiment: str, seed: int) -> Path:
        return Path(self.checkpoints) / f"{self.preset}-{variant}" / experiment / seed_folder(seed)

    @property
    def out_dir(self) -> Path:
        return Path(self.out or f"reports/{self.preset}")
