"""Parameters of ``croptrail train``: what to train, on which stores, at which size, for how long, where.

The defaults are params.yaml's, the CPU-sized configuration of the default pipeline (width 1/16, 64x48 network
input, 80 optimizer steps: all 24 trainings of both presets in ~11 minutes on a 2-core machine; tests/test_defaults.py
keeps the two equal); ``params-paper.yaml``
holds the paper's (width 1.0, 640x480 / the named size bup20 = W 416 x H 704, 500 epochs, validation every 5,
StepLR every 100).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from models.trained import check_seeds, is_registered, seed_folder
from stages.runtime import InputStores, input_stores
from stages.train.errors import TrainError
from stages.train.experiments import Experiment, parse_experiment

ModelName = Literal["unet", "deeplabv3", "t-gru", "st-gru", "t-atte", "st-atte"]
PoseSource = Literal["wheel", "refined", "kiss_icp", "rgbd_odom", "gt"]
Preset = Literal["field", "glasshouse"]
#: Input sides must be multiples of this (UNet: 4 poolings; DeepLabV3: output stride 16).
SIZE_DIVISOR = 16
#: Checkpoint selection metric per preset (paper §IV-D: wIoU for SB20 (field), mIoU for BUP20 (glasshouse)).
PRESET_METRIC = {"field": "wiou", "glasshouse": "miou"}
#: Named network inputs (width, height) and their RGB resize: the paper's SB20 640x480 and BUP20 H 704 x W 416
#: (bicubic RGB, nearest labels; Δ scaled per axis, paper Eq. 4), reference-notes.md.
NAMED_SIZES: dict[str, tuple[tuple[int, int], Literal["area", "bicubic"]]] = {
    "sb20": ((640, 480), "area"),
    "bup20": ((416, 704), "bicubic"),
}
#: Training length when steps and epochs are both set to null.
DEFAULT_EPOCHS = 8
#: The default budget (params.yaml's): optimizer steps, with validation and learning-rate decay every 40 steps.
DEFAULT_STEPS = 80
#: Keys that only mean something in a step run: an input that names epochs but none of these runs by epochs.
_STEP_RUN_KEYS = ("steps", "val_every_steps", "decay_steps")


class TrainConfig(BaseModel):
    """``croptrail train``: raw + sequences (+ registration for ST models) -> a trained model folder."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    # ---- what
    experiment: str | None = Field(
        None, description="<model>-<spacing>[-<odometry>] (e.g. st-atte-random-refined): sets model, spacing, odometry"
    )
    model: ModelName = "st-atte"
    spacing: str = Field("random", description="spacing mode of sequences.zarr to train on (regular | random)")
    odometry: PoseSource = Field("refined", description="pose source of Δ (ST models only)")
    preset: Preset = Field("field", description="data set kind: fusion levels (paper §IV-E) and selection metric")
    # ---- inputs / output (None: data/<preset>/..., checkpoints/<preset>/<experiment>)
    raw: str | None = None
    sequences: str | None = None
    registration: str | None = Field(None, description="registration.zarr; needed by ST models only")
    out: str | None = Field(None, description="output folder (default checkpoints/<preset>/<experiment>)")
    train_split: str = "train"
    val_split: str = "val"
    # ---- network
    width: float = Field(0.0625, gt=0, le=4, description="channel width multiplier (1.0 = paper: UNet 64..1024)")
    size: tuple[int, int] = Field(
        (64, 48),
        description="network input (width, height), multiples of 16, or a name: sb20 (640x480), bup20 (the paper's "
        "BUP20 input, W 416 x H 704, bicubic RGB)",
    )
    rgb_resize: Literal["area", "bicubic"] = Field(
        "area", description="how RGB frames are resized to the input (labels: nearest); a named size sets its own"
    )
    levels: list[str] | None = Field(None, description="fusion levels (default per preset, reference-notes.md)")
    gate: Literal["sigmoid", "tanh"] = Field("sigmoid", description="SSMA gate: paper sigmoid | authors' tanh")
    rounding: Literal["round", "trunc"] = Field("round", description="warp destination cell: round | authors' trunc")
    output_stride: Literal[8, 16] = Field(16, description="DeepLabV3 output stride")
    class_weights: Literal["data", "published"] = Field(
        "data",
        description="loss and wIoU weights: data = 1/ln(1.02 + f) of the training labels (paper Eq. 9); published = "
        "the data set's own (BUP20/SB20 yaml, raw.zarr attr published.weights)",
    )
    # ---- optimisation (paper §IV-E)
    batch_size: int = Field(4, ge=1, le=256)
    # Training length: optimizer steps (equal budgets across experiments whose data sets differ in size) or epochs.
    # Defaults: DEFAULT_STEPS steps. Epochs given without steps: an epoch run (the step-run defaults do not apply).
    # Both null: DEFAULT_EPOCHS epochs. Both given: the epochs cap the run and must leave room for the steps.
    steps: int | None = Field(
        DEFAULT_STEPS, ge=1, le=100_000_000, description="optimizer steps (the budget; epochs then unbounded)"
    )
    epochs: int | None = Field(
        None, ge=1, le=100_000, description="epochs (when steps is not given), or a cap on epochs (default: no cap)"
    )
    lr: float = Field(1e-3, gt=0)
    step_size: int = Field(
        10,
        ge=1,
        description="StepLR: epochs between learning-rate decays, converted to steps (epoch runs; paper 100, code 10)",
    )
    decay_steps: int | None = Field(
        40,
        ge=1,
        description="StepLR: optimizer steps between decays (null: steps/5 "
        "in step runs, step_size epochs in epoch runs)",
    )
    gamma: float = Field(0.8, gt=0, le=1, description="StepLR decay factor")
    val_every: int = Field(1, ge=1, description="validate every k epochs (epoch runs; paper 5)")
    val_every_steps: int | None = Field(
        40, ge=1, description="validate every k optimizer steps (step runs; null: steps/5)"
    )
    patience: int = Field(10, ge=1, description="early stopping: validations without a lower validation loss")
    monitor: Literal["auto", "wiou", "miou"] = Field(
        "auto", description="best-checkpoint metric; auto: field wIoU, glasshouse mIoU"
    )
    seed: int = Field(0, ge=0, description="seed of this training (initialisation, shuffling)")
    seeds: list[int] = Field(
        default_factory=lambda: [0],
        description="the seeds of the experiment matrix (dvc.yaml "
        "trains every experiment once per seed; evaluate aggregates over them)",
    )
    # ---- engine
    num_workers: int = Field(1, ge=0, le=64, description="DataLoader worker processes (0 = in the training process)")
    cache: bool = Field(
        True, description="keep decoded, resized samples in memory after their first read (small data sets)"
    )
    accelerator: Literal["auto", "cpu", "gpu", "cuda", "mps"] = "auto"
    devices: int | Literal["auto"] = Field("auto", description="devices per node (GPUs), or auto")
    strategy: Literal["auto", "ddp", "ddp_spawn", "ddp_find_unused_parameters_true"] = Field(
        "auto", description="ddp: multi-GPU / multi-node data parallel (BatchNorm synchronised)"
    )
    num_nodes: int = Field(1, ge=1)
    precision: Literal["32-true", "16-mixed", "bf16-mixed"] = Field(
        "32-true",
        description="Lightning precision: 32-true; bf16-mixed (bfloat16 autocast, CPU or a GPU with bf16); "
        "16-mixed (float16 autocast, CUDA only)",
    )
    channels_last: bool = Field(False, description="the network in channels_last memory format (measured: README)")
    compile: bool = Field(
        False, description="torch.compile the network (inductor; eager with one notice where it cannot work)"
    )
    threads: int | None = Field(
        1, ge=1, description="torch CPU threads (null: torch's choice; 1 suits a shared machine, README)"
    )
    deterministic: bool = Field(
        False, description="torch deterministic algorithms (slower; CPU runs are reproducible anyway)"
    )
    resume: bool = Field(False, description="continue from <out>/last.ckpt when it exists")
    max_train_batches: int | None = Field(
        None, ge=1, description="batches per training epoch at most, for tiny CI runs (default: all)"
    )
    max_val_batches: int | None = Field(
        None, ge=1, description="batches per validation at most, for tiny CI runs (default: all)"
    )

    @model_validator(mode="before")
    @classmethod
    def _experiment(cls, data: Any) -> Any:
        if not isinstance(data, dict) or data.get("experiment") is None:
            return data
        try:
            exp = parse_experiment(str(data["experiment"]))
        except TrainError as exc:
            raise ValueError(str(exc)) from None
        given = {"model": exp.model, "spacing": exp.spacing, "odometry": exp.odometry}
        clash = [k for k, v in given.items() if v is not None and k in data and data[k] != v]
        if clash:
            raise ValueError(
                f"experiment {data['experiment']!r} sets {', '.join(f'{k}={given[k]}' for k in clash)}, but "
                f"{', '.join(f'{k}={data[k]}' for k in clash)} was given too: give one or the other"
            )
        return {**data, **{k: v for k, v in given.items() if v is not None}}

    @model_validator(mode="before")
    @classmethod
    def _named_size(cls, data: Any) -> Any:
        if not isinstance(data, dict) or not isinstance(data.get("size"), str):
            return data
        name = data["size"].strip().lower()
        if name not in NAMED_SIZES:
            return data  # the size validator says what sizes look like
        size, resize = NAMED_SIZES[name]
        return {**data, "size": size, "rgb_resize": data.get("rgb_resize", resize)}

    @model_validator(mode="before")
    @classmethod
    def _length(cls, data: Any) -> Any:
        """One set of defaults (params.yaml's 80-step budget) that still lets a file or flag ask for epochs alone:
        ``epochs: 3`` without ``steps`` is a 3-epoch run, not 80 steps capped at 3 epochs; ``steps: 50`` without a
        validation and decay cadence gets steps/5 for each (the default 40 belongs to the default 80 steps)."""
        if not isinstance(data, dict):
            return data
        epoch_run = data.get("steps", DEFAULT_STEPS if data.get("epochs") is None else None) is None
        if epoch_run:
            data = {**{key: None for key in _STEP_RUN_KEYS if key not in data}, **data}
            return data if data.get("epochs") is not None else {**data, "epochs": DEFAULT_EPOCHS}
        if data.get("steps") is not None and data["steps"] != DEFAULT_STEPS:  # another budget: its own cadence
            return {**{key: None for key in _STEP_RUN_KEYS[1:] if key not in data}, **data}
        return data

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, value: list[int]) -> list[int]:
        return check_seeds(value, "train.seeds")

    @field_validator("size", mode="before")
    @classmethod
    def _size_list(cls, value: Any) -> Any:
        return tuple(value) if isinstance(value, list) else value  # YAML gives lists

    @field_validator("size")
    @classmethod
    def _size(cls, value: tuple[int, int]) -> tuple[int, int]:
        w, h = value
        if w <= 0 or h <= 0 or w % SIZE_DIVISOR or h % SIZE_DIVISOR:
            raise ValueError(
                f"network input {w}x{h} does not work: both sides must be positive multiples of {SIZE_DIVISOR} "
                "(UNet's 4 poolings, DeepLabV3's output stride), e.g. "
                f"{max(16, w // 16 * 16)}x{max(16, h // 16 * 16)}; "
                "128x96, 192x144 and 640x480 keep a 4:3 camera's aspect"
            )
        return value

    @model_validator(mode="after")
    def _consistent(self) -> TrainConfig:
        if self.steps is None:
            assert self.epochs is not None
            if self.val_every > self.epochs:
                raise ValueError(
                    f"val_every={self.val_every} > epochs={self.epochs}: no validation would run, so no best checkpoint"
                )
            if self.val_every_steps is not None:
                raise ValueError(
                    f"val_every_steps={self.val_every_steps} is for step budgets, but this run counts epochs "
                    f"(epochs={self.epochs}, steps not set): use val_every (epochs), or set steps"
                )
        elif self.validation_steps > self.steps:
            raise ValueError(
                f"val_every_steps={self.validation_steps} > steps={self.steps}: no validation would run, so no "
                "best checkpoint"
            )
        elif self.steps % self.validation_steps:
            raise ValueError(
                f"steps={self.steps} is not a multiple of val_every_steps={self.validation_steps}: the last "
                f"{self.steps % self.validation_steps} steps would never be validated (the best checkpoint could not "
                "be "
                "the end of training). Make steps a multiple of val_every_steps"
            )
        if self.train_split == self.val_split:
            raise ValueError(f"train_split and val_split are both {self.train_split!r}: validate on held-out data")
        return self

    # ------------------------------------------------------------------------------------------- derived
    @property
    def validation_steps(self) -> int:
        """Optimizer steps between validations of a step run."""
        assert self.steps is not None
        if self.val_every_steps is not None:
            return self.val_every_steps
        # default: about 5 validations, the last one at the end (the largest divisor of steps <= steps / 5)
        return next(d for d in range(max(1, self.steps // 5), 0, -1) if self.steps % d == 0)

    def schedule_steps(self, batches_per_epoch: int) -> int:
        """Optimizer steps between learning-rate decays (the schedule is per step)."""
        if self.decay_steps is not None:
            return self.decay_steps
        if self.steps is not None:
            return max(1, self.steps // 5)
        return max(1, self.step_size * batches_per_epoch)

    @property
    def exp(self) -> Experiment:
        return Experiment(self.model, self.spacing, self.odometry if is_registered(self.model) else None)

    @property
    def registered(self) -> bool:
        return is_registered(self.model)

    @property
    def metric(self) -> str:
        return PRESET_METRIC[self.preset] if self.monitor == "auto" else self.monitor

    @property
    def stores(self) -> InputStores:
        """raw, sequences and registration paths, defaulted by ``stages.runtime.input_stores`` (as evaluate's)."""
        return input_stores(self.preset, raw=self.raw, sequences=self.sequences, registration=self.registration)

    @property
    def raw_path(self) -> str:
        return self.stores.raw

    @property
    def sequences_path(self) -> str:
        return self.stores.sequences

    @property
    def registration_path(self) -> str | None:
        return self.stores.registration

    @property
    def out_dir(self) -> Path:
        return Path(self.out or default_out(self.preset, self.exp.name, self.seed))


def default_out(preset: str, experiment: str, seed: int) -> str:
    """Where the default pipeline keeps one training: ``checkpoints/<preset>/<experiment>/seed<seed>``."""
    return f"checkpoints/{preset}/{experiment}/{seed_folder(seed)}"
