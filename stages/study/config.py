"""Parameters of ``croptrail study``: the mechanism check of the registration (issue 12, part 5).

The study runs its own small pipeline under ``data/study/<preset>/``: a simulated data set whose labelled
frames carry large saturated glare patches (``simulate.colour.labelled_glare``; the labels keep the true class
underneath, the frames before are clean), then extract, refine, sequences (random spacing), register, and four
trainings at a CPU size on the same samples, seed and budget:

- ``unet``: the still image only: the class under the glare is lost;
- ``t-atte``: the earlier frames, carried unregistered;
- ``st-atte``: the earlier frames, carried registered by Δ;
- ``st-atte-identity``: the ST network with Δ forced to the identity (every shift 0), the ablation; by
  construction the same computation as T-Atte, so it must score like it.

Each stage section here (``simulate``, ``refine``, ``sequences``, ``train``) holds *overrides* of that stage's own
parameters, merged key by key onto the study's defaults below and validated by the stage's own config; paths
are the study's and cannot be set.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from data_schema.errors import pydantic_message

Preset = Literal["field", "glasshouse"]
#: The steps of the study, in order; ``start_at`` skips the earlier ones (their outputs must exist).
STEPS = ("simulate", "extract", "refine", "sequences", "register", "train", "evaluate")
Step = Literal["simulate", "extract", "refine", "sequences", "register", "train", "evaluate"]
#: The four trainings: arm name -> (model, registration the network is fed: "real" Δ, "identity" Δ or none).
ARMS: dict[str, tuple[str, str | None]] = {
    "unet": ("unet", None),
    "t-atte": ("t-atte", None),
    "st-atte": ("st-atte", "real"),
    "st-atte-identity": ("st-atte", "identity"),
}
#: The one spacing mode of the study's sequences store.
SPACING = "random"

DEFAULT_SIMULATE: dict[str, Any] = {
    # 6 recordings of 12 s at 256x192 (~50 frames/s to simulate here): 3 train, 1 val, 2 eval (~110 eval frames).
    "recordings": 6,
    "duration": 12.0,
    "width": 256,
    "height": 192,
    "fps": 15.0,
    "seed": 0,
    "label_every": 3,
    # every labelled frame gets glare patches covering 15-30 % of the image; no other glare anywhere
    "colour": {"glare_probability": 0.0, "labelled_glare": 1.0},
}
DEFAULT_REFINE: dict[str, Any] = {
    # the kiss-icp cross-check only reports; it is not needed for Δ
    "kiss_icp": {"enabled": False},
}
DEFAULT_SEQUENCES: dict[str, Any] = {
    # paper Eq. 8 random spacing, one draw per labelled frame; samples reaching before frame 0 are dropped, so every
    # sample has a real history (a clamped one would repeat the glared frame itself)
    "length": 5,
    "seed": 0,
    "start": "drop",
    "spacings": {SPACING: {"delta_max": 6, "variants": 1}},
}
DEFAULT_TRAIN: dict[str, Any] = {
    # the CPU size of the default pipeline (width 1/16, 128x96) with a longer budget; the same for all four arms
    "width": 0.0625,
    "size": [128, 96],
    "batch_size": 4,
    "epochs": 8,
    "lr": 0.001,
    "step_size": 10,
    "gamma": 0.8,
    "val_every": 1,
    "patience": 100,
    "seed": 0,
    "num_workers": 0,
    "cache": True,
    "threads": 1,
    "accelerator": "cpu",
}
#: Keys of the stage configs that the study sets itself.
OWN_KEYS = {
    "simulate": {"preset", "out", "preview"},
    "refine": {"raw", "out", "report"},
    "sequences": {"raw", "out", "splits"},
    "train": {
        "experiment",
        "model",
        "spacing",
        "odometry",
        "preset",
        "raw",
        "sequences",
        "registration",
        "out",
        "train_split",
        "val_split",
        "resume",
    },
}


def deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``over`` on top, nested mappings merged key by key."""
    out = copy.deepcopy(dict(base))
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


class SplitCounts(BaseModel):
    """Whole recordings per split, in recording order: the first ``train``, the next ``val``, the last ``eval``."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    train: int = Field(3, ge=1)
    val: int = Field(1, ge=1)
    eval: int = Field(2, ge=1)

    @property
    def total(self) -> int:
        return self.train + self.val + self.eval


class StudyConfig(BaseModel):
    """``croptrail study``: the registration mechanism check, data to table."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    presets: list[Preset] = Field(
        default_factory=list,
        description="presets dvc.yaml runs the study for (its `study` stage iterates over them). Empty by default: "
        "the study (13.6 min measured on the shared 2-core machine) is not part of `dvc repro`; "
        "`dvc exp run -S 'study.presets=[field]'` runs it",
    )
    preset: Preset = Field(
        "field", description="scene preset of this run (fusion levels and selection metric follow it)"
    )
    data: str | None = Field(
        None, description="folder of the study's stores and trainings (default data/study/<preset>)"
    )
    report: str | None = Field(None, description="report folder (default reports/study/<preset>)")
    start_at: Step = Field("simulate", description="first step to run; the outputs of the earlier ones must exist")
    odometry: Literal["wheel", "refined", "kiss_icp", "rgbd_odom", "gt"] = Field(
        "refined", description="pose source of the ST model's Δ (the paper's refined RGB-D odometry)"
    )
    splits: SplitCounts = SplitCounts()
    simulate: dict[str, Any] = Field(default_factory=dict, description="overrides of the simulate parameters")
    refine: dict[str, Any] = Field(default_factory=dict, description="overrides of the refine parameters")
    sequences: dict[str, Any] = Field(default_factory=dict, description="overrides of the sequences parameters")
    train: dict[str, Any] = Field(default_factory=dict, description="overrides of the train parameters (all four arms)")
    parallel_trainings: int = Field(
        2, ge=1, le=4, description="trainings run at once (one process each, train.threads torch threads)"
    )
    bootstrap: int = Field(2000, ge=100, le=100_000, description="bootstrap resamples of the eval images")
    bootstrap_seed: int = Field(0, ge=0)
    confidence: float = Field(0.95, gt=0.5, lt=1)
    target_gain: float = Field(5.0, description="IoU points ST-Atte must gain over T-Atte on the affected pixels")
    batch_size: int = Field(8, ge=1, le=256, description="evaluation batch size")

    @field_validator("simulate", "refine", "sequences", "train", mode="before")
    @classmethod
    def _mapping(cls, value: Any) -> Any:
        return {} if value is None else value

    @model_validator(mode="after")
    def _check(self) -> StudyConfig:
        for section, values in (
            ("simulate", self.simulate),
            ("refine", self.refine),
            ("sequences", self.sequences),
            ("train", self.train),
        ):
            own = sorted(OWN_KEYS[section] & set(values))
            if own:
                raise ValueError(f"study.{section} cannot set {', '.join(own)}: the study sets those itself")
        recordings = self.simulate_config().recordings
        if recordings != self.splits.total:
            raise ValueError(
                f"the study splits {self.splits.total} recordings (splits train {self.splits.train} + val "
                f"{self.splits.val} + "
                f"eval {self.splits.eval}) but simulates {recordings} (study.simulate.recordings): make them equal"
            )
        self.refine_config()
        self.sequences_config([])
        for arm in ARMS:
            self.train_config(arm)
        return self

    # ------------------------------------------------------------------------------------------- paths
    @property
    def data_dir(self) -> Path:
        return Path(self.data or f"data/study/{self.preset}")

    @property
    def report_dir(self) -> Path:
        return Path(self.report or f"reports/study/{self.preset}")

    def path(self, name: str) -> str:
        """Where the study keeps ``bags``, ``raw``, ``poses``, ``sequences``, ``registration``, ``identity``,
        ``refine``."""
        files = {
            "bags": "bags",
            "raw": "raw.zarr",
            "poses": "poses.zarr",
            "sequences": "sequences.zarr",
            "registration": "registration.zarr",
            "identity": "registration-identity.zarr",
            "refine": "refine-report",
        }
        return str(self.data_dir / files[name])

    def model_dir(self, arm: str) -> Path:
        return self.data_dir / "models" / arm

    # ---------------------------------------------------------------------------------- stage configs
    def simulate_config(self) -> Any:
        from stages.simulate import SimulateConfig

        values = deep_merge(DEFAULT_SIMULATE, self.simulate)
        return _validate(SimulateConfig, "simulate", {**values, "preset": self.preset, "out": self.path("bags")})

    def extract_config(self) -> Any:
        from stages.extract import ExtractConfig

        return ExtractConfig(inputs=[self.path("bags")], out=self.path("raw"))

    def refine_config(self) -> Any:
        from stages.refine import RefineConfig

        values = deep_merge(DEFAULT_REFINE, self.refine)
        return _validate(
            RefineConfig,
            "refine",
            {**values, "raw": self.path("raw"), "out": self.path("poses"), "report": self.path("refine")},
        )

    def sequences_config(self, recordings: list[str]) -> Any:
        """Splits by list: the first ``splits.train`` recordings train, the next ``splits.val`` validate, the rest
        evaluate."""
        from stages.sequences import SequencesConfig

        values = deep_merge(DEFAULT_SEQUENCES, self.sequences)
        spacings = values.get("spacings", {})
        if list(spacings) != [SPACING]:
            raise ValueError(
                f"study.sequences.spacings must hold exactly one mode named {SPACING!r}, got {list(spacings)}"
            )
        names = list(recordings) or [f"recording{k}" for k in range(self.splits.total)]
        s = self.splits
        lists = {"train": names[: s.train], "val": names[s.train : s.train + s.val], "eval": names[s.train + s.val :]}
        return _validate(
            SequencesConfig,
            "sequences",
            {
                **values,
                "raw": self.path("raw"),
                "out": self.path("sequences"),
                "splits": {"by": "list", "lists": lists},
            },
        )

    def train_config(self, arm: str) -> Any:
        from stages.train import TrainConfig

        model, registration = ARMS[arm]
        values = deep_merge(DEFAULT_TRAIN, self.train)
        own: dict[str, Any] = {
            "model": model,
            "spacing": SPACING,
            "odometry": self.odometry,
            "preset": self.preset,
            "raw": self.path("raw"),
            "sequences": self.path("sequences"),
            "out": str(self.model_dir(arm)),
            "train_split": "train",
            "val_split": "val",
        }
        if registration is not None:
            own["registration"] = self.path("identity" if registration == "identity" else "registration")
        return _validate(TrainConfig, "train", {**values, **own})


def _validate(model: type[BaseModel], section: str, values: dict[str, Any]) -> Any:
    try:
        return model.model_validate(values)
    except ValidationError as exc:
        problems = "; ".join(
            f"study.{section}.{'.'.join(str(p) for p in e['loc'])}: {pydantic_message(e)}"
            if e["loc"]
            else f"study.{section}: {pydantic_message(e)}"
            for e in exc.errors()
        )
        raise ValueError(problems) from None
