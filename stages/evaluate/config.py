"""Parameters of ``croptrail evaluate``: which trained folders fill which cell of the paper's tables.

``experiments`` is the experiment matrix: the folder names under ``checkpoints/<preset>/``, written
``<model>-<spacing>[-<odometry>]`` (see ``stages.train.experiments``), each holding one folder per seed
(``seed<k>``, ``seeds``). dvc.yaml's ``train`` stage iterates over the same lists (``${evaluate.experiments}`` x
``${train.seeds}``), so every folder evaluate reads is one a DVC stage trains. What a
folder holds (model, training spacing, pose source) is read from its ``model.json``; the tables are then:

- Table I: every model trained on ``spacing`` (random), ST models with ``odometry`` (refined); tested on ``spacing``;
- Table II: T-/ST- models trained on ``regular`` spacing (ST with ``odometry``), tested on ``regular`` and ``spacing``;
- Table III: ST models trained on ``spacing`` with ``ablation_odometry`` (wheel) vs ``odometry`` (refined).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from models.trained import check_seeds
from models.trained.errors import ExperimentError
from models.trained.experiments import parse_experiment
from stages.options import model_input_options, option
from stages.runtime import ReadsModelStores

#: The paper's twelve trainings per data set (Tables I-III).
PAPER_EXPERIMENTS = [
    "unet-random",
    "deeplabv3-random",
    "t-gru-random",
    "st-gru-random-refined",
    "t-atte-random",
    "st-atte-random-refined",
    "t-gru-regular",
    "st-gru-regular-refined",
    "t-atte-regular",
    "st-atte-regular-refined",
    "st-gru-random-wheel",
    "st-atte-random-wheel",
]


def _check_names(value: list[str]) -> list[str]:
    duplicates = sorted({v for v in value if value.count(v) > 1})
    if duplicates:
        raise ValueError(f"experiments lists {duplicates} more than once")
    for name in value:  # a wrong name is told apart here, before any folder is looked for
        try:
            parse_experiment(name)
        except ExperimentError as exc:
            raise ValueError(str(exc)) from None
    return value


#: raw, sequences and registration: declared once for train and evaluate (stages.options).
MODEL_INPUTS = model_input_options()


class EvaluateConfig(ReadsModelStores, BaseModel):
    """``croptrail evaluate``: trained folders + raw/sequences/registration -> tables (md, JSON), PNGs, DVC metrics."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    preset: Literal["field", "glasshouse"] = option(
        "field", "field (metric wIoU) or glasshouse (metric mIoU)", metavar="PRESET"
    )
    experiments: list[str] = option(
        list(PAPER_EXPERIMENTS),
        "experiments to evaluate, comma-separated <model>-<spacing>[-<odometry>] names: the trained folders under "
        "--checkpoints (the dvc train matrix)",
        show_default="params evaluate.experiments; unset: the paper's 12",
    )
    ablations: list[str] = Field(
        default_factory=list,
        description="more trained folders, with their own seeds (ablation_seeds): the Table II/III experiments "
        "of a profile that gives the main comparison more seeds (dvc.yaml's train_ablations matrix)",
    )
    ablation_seeds: list[int] | None = Field(
        default_factory=lambda: [0], description="seeds of the ablations (null: the seeds of the experiments)"
    )
    raw: str | None = MODEL_INPUTS[0]
    sequences: str | None = MODEL_INPUTS[1]
    registration: str | None = MODEL_INPUTS[2]
    checkpoints: str | None = option(
        None, "folder holding the trained folders (default checkpoints/<preset>)", metavar="PATH"
    )
    out: str | None = option(None, "report folder (default reports/evaluate/<preset>)", metavar="PATH")
    metrics: str | None = option(None, "DVC metrics JSON (default metrics/evaluate/<preset>.json)", metavar="PATH")
    seeds: list[int] = Field(
        default_factory=lambda: [0],
        description="seeds of every experiment: folders "
        "<checkpoints>/<experiment>/seed<k> (the CLI's default: params train.seeds)",
    )
    split: str = option("eval", "split of sequences.zarr to evaluate on")
    in_sample: bool = option(
        False,
        "allow a split the models were trained or validated on (the titles say so)",
        flag="--in-sample/--held-out",
    )
    bootstrap: int = option(
        1000, "bootstrap resamples (seeds and blocks of eval images: two-level intervals)", ge=10, le=100_000
    )
    bootstrap_seed: int = Field(0, ge=0, description="seed of the resampled image index sets (shared by every model)")
    confidence: float = Field(0.95, gt=0, lt=1, description="confidence of the bootstrap intervals")
    spacing: str = Field("random", description="spacing of Tables I and III (trained and tested on it)")
    regular: str = Field("regular", description="training spacing of Table II")
    odometry: str = Field("refined", description="pose source of the ST models in Tables I and II")
    ablation_odometry: str = Field("wheel", description="pose source compared against `odometry` in Table III")
    block_frames: int | None = Field(
        None,
        ge=1,
        description="eval-side resampling unit: runs of this many consecutive labelled frames (null: whole "
        "recordings, the default: neighbouring labelled frames overlap by 80-94 %)",
    )
    claim_margin: float = Field(
        1.0, ge=0, le=20, description="points: the margin of the claims' 'no gain' and 'loss' rules (claims.md)"
    )
    profile: str | None = Field(
        None,
        description="the registered params profile this run is meant to be (e.g. params-bench.yaml): claims.md "
        "says whether params_file equals it",
    )
    params_file: str = Field("params.yaml", description="the params file the run used (compared with profile)")
    batch_size: int = option(8, "samples per batch", ge=1, le=256)
    device: Literal["auto", "cpu", "cuda"] = option("auto", "auto, cpu or cuda", metavar="DEVICE")
    num_workers: int = Field(0, ge=0, le=64)
    cache: bool = Field(
        True, description="keep decoded eval samples in memory between the models that read the same ones"
    )
    threads: int | None = Field(1, ge=1, description="torch CPU threads (null: torch's choice; see train.threads)")
    panels: int = option(3, "eval samples shown in the qualitative figure (evenly spaced)", ge=0, le=12)

    @field_validator("experiments")
    @classmethod
    def _experiments(cls, value: list[str]) -> list[str]:
        if not value:
            raise ValueError("experiments must name at least one trained folder")
        return _check_names(value)

    @field_validator("ablations")
    @classmethod
    def _ablations(cls, value: list[str]) -> list[str]:
        return _check_names(value)

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, value: list[int]) -> list[int]:
        return check_seeds(value, "evaluate.seeds")

    @field_validator("ablation_seeds")
    @classmethod
    def _ablation_seeds(cls, value: list[int] | None) -> list[int] | None:
        return None if value is None else check_seeds(value, "evaluate.ablation_seeds")

    @model_validator(mode="after")
    def _no_overlap(self) -> EvaluateConfig:
        both = sorted(set(self.experiments) & set(self.ablations))
        if both:
            raise ValueError(f"{both} are listed in both experiments and ablations: list each once")
        return self

    def folders(self) -> list[tuple[str, int]]:
        """(experiment, seed) of every trained folder evaluated."""
        extra = self.seeds if self.ablation_seeds is None else self.ablation_seeds
        return [(n, s) for n in self.experiments for s in self.seeds] + [(n, s) for n in self.ablations for s in extra]

    @property
    def checkpoints_dir(self) -> Path:
        return Path(self.checkpoints or f"checkpoints/{self.preset}")

    @property
    def out_dir(self) -> Path:
        return Path(self.out or f"reports/evaluate/{self.preset}")

    @property
    def metrics_path(self) -> Path:
        return Path(self.metrics or f"metrics/evaluate/{self.preset}.json")
