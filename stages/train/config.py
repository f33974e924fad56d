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
from stages.options import facts, model_input_options, option
from stages.runtime import ReadsModelStores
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


#: raw, sequences and registration: declared once for train and evaluate (stages.options).
MODEL_INPUTS = model_input_options()


class TrainConfig(ReadsModelStores, BaseModel):
    """``croptrail train``: raw + sequences (+ registration for ST models) -> a trained model folder."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    # ---- what
    experiment: str | None = option(
        None,
        "sets --model, --spacing and --odometry at once: <model>-<spacing>, plus -<odometry> for ST models, e.g. "
        "st-atte-random-refined, unet-random",
        show_default="none: --model, --spacing, --odometry",
    )
    model: ModelName = option("st-atte", "unet, deeplabv3, t-gru, st-gru, t-atte or st-atte", resume=True)
    spacing: str = option("random", "spacing mode of sequences.zarr to train on: regular or random", resume=True)
    odometry: PoseSource = option(
        "refined",
        "pose source of Δ for ST models: wheel, refined, gt, kiss_icp or rgbd_odom",
        metavar="SOURCE",
        resume=True,
    )
    preset: Preset = option(
        "field",
        "field (SB20-like, wIoU) or glasshouse (BUP20-like, mIoU): fusion levels (paper §IV-E), selection metric, "
        "default paths",
        metavar="PRESET",
        resume=True,
    )
    # ---- inputs / output (None: data/<preset>/..., checkpoints/<preset>/<experiment>)
    raw: str | None = MODEL_INPUTS[0]
    sequences: str | None = MODEL_INPUTS[1]
    registration: str | None = MODEL_INPUTS[2]
    out: str | None = option(
        None, "output folder", metavar="PATH", show_default="checkpoints/<preset>/<experiment>/seed<seed>"
    )
    train_split: str = Field("train", json_schema_extra=facts(resume=True))
    val_split: str = Field("val", json_schema_extra=facts(resume=True))
    # ---- network
    width: float = option(0.0625, "channel width multiplier (1.0 = paper: UNet 64..1024)", gt=0, le=4, resume=True)
    size: tuple[int, int] = option(
        (64, 48),
        "network input width x height, multiples of 16 (e.g. 640x480), or a name: sb20 (640x480), bup20 (the paper's "
        "BUP20 input, W 416 x H 704, bicubic RGB)",
        form="size",
        resume=True,
    )
    rgb_resize: Literal["area", "bicubic"] = Field(
        "area", description="how RGB frames are resized to the input (labels: nearest); a named size sets its own"
    )
    levels: list[str] | None = Field(
        None, description="fusion levels (default per preset, reference-notes.md)", json_schema_extra=facts(resume=True)
    )
    gate: Literal["sigmoid", "tanh"] = Field(
        "sigmoid", description="SSMA gate: paper sigmoid | authors' tanh", json_schema_extra=facts(resume=True)
    )
    rounding: Literal["round", "trunc"] = Field(
        "round", description="warp destination cell: round | authors' trunc", json_schema_extra=facts(resume=True)
    )
    output_stride: Literal[8, 16] = Field(
        8,
        description="DeepLabV3 output stride (8: torchvision's deeplabv3_resnet50; 16: the lighter variant). Where "
        "the feature map is smaller than the largest ASPP rate the rates are scaled to it (models.deeplab.aspp_rates; "
        "recorded in model.json as a deviation)",
        json_schema_extra=facts(resume=True),
    )
    class_weights: Literal["data", "published"] = option(
        "data",
        "loss and wIoU class weights: data = 1/ln(1.02 + f) of the training labels (paper Eq. 9); published = "
        "the data set's own (BUP20/SB20 yaml, raw.zarr attr published.weights)",
    )
    # ---- optimisation (paper §IV-E)
    batch_size: int = option(4, "samples per batch (per device)", ge=1, le=256)
    # Training length: optimizer steps (equal budgets across experiments whose data sets differ in size) or epochs.
    # Defaults: DEFAULT_STEPS steps. Epochs given without steps: an epoch run (the step-run defaults do not apply).
    # Both null: DEFAULT_EPOCHS epochs. Both given: the epochs cap the run and must leave room for the steps.
    steps: int | None = option(
        DEFAULT_STEPS,
        "optimizer steps: the training budget (--epochs alone: an epoch run instead)",
        ge=1,
        le=100_000_000,
    )
    epochs: int | None = option(
        None,
        "epochs (without --steps: an epoch run), or a cap on the epochs of a step run (default: no cap)",
        ge=1,
        le=100_000,
    )
    lr: float = option(1e-3, "Adam learning rate (paper 1e-3)", gt=0)
    step_size: int = Field(
        10,
        ge=1,
        description="StepLR: epochs between learning-rate decays, converted to steps (epoch runs; paper 100, code 10)",
    )
    decay_steps: int | None = option(
        40,
        "StepLR: optimizer steps between learning-rate decays (null: steps/5 in step runs, step_size epochs in epoch "
        "runs)",
        ge=1,
    )
    gamma: float = Field(0.8, gt=0, le=1, description="StepLR decay factor")
    val_every: int = option(1, "validate every k epochs (epoch runs; paper 5)", ge=1)
    val_every_steps: int | None = option(40, "validate every k optimizer steps (step budgets; null: steps/5)", ge=1)
    patience: int = option(10, "early stopping: validations without a lower validation loss", ge=1)
    monitor: Literal["auto", "wiou", "miou"] = Field(
        "auto", description="best-checkpoint metric; auto: field wIoU, glasshouse mIoU"
    )
    seed: int = option(0, "seed of this training (initialisation and shuffling)", ge=0)
    seeds: list[int] = Field(
        default_factory=lambda: [0],
        description="the seeds of the experiment matrix (dvc.yaml "
        "trains every experiment once per seed; evaluate aggregates over them)",
    )
    # ---- engine
    num_workers: int = option(
        1,
        "torch DataLoader worker processes that read and decode samples beside the training process (0 = in it). "
        "train has no --workers: it runs in one process",
        flag="--loader-workers",
        metavar="N",
        ge=0,
        le=64,
    )
    cache: bool = option(True, "keep decoded, resized samples in memory after their first read (small data sets)")
    accelerator: Literal["auto", "cpu", "gpu", "cuda", "mps"] = option(
        "auto", "Lightning accelerator: auto, cpu, gpu, cuda or mps"
    )
    devices: int | Literal["auto"] = option("auto", "devices per node (GPUs), or auto", form="count_or_auto")
    strategy: Literal["auto", "ddp", "ddp_spawn", "ddp_find_unused_parameters_true"] = option(
        "auto",
        "auto, ddp or ddp_spawn (multi-GPU / multi-node data parallel, BatchNorm synchronised), or "
        "ddp_find_unused_parameters_true",
    )
    num_nodes: int = option(1, "nodes for DDP", ge=1)
    precision: Literal["32-true", "16-mixed", "bf16-mixed"] = option(
        "32-true",
        "Lightning precision: 32-true; bf16-mixed (bfloat16 autocast, CPU or a GPU with bf16); 16-mixed (float16 "
        "autocast, CUDA only)",
    )
    channels_last: bool = option(False, "the network in channels_last memory format (measured: docs/measured.md)")
    compile: bool = option(False, "torch.compile the network (inductor; eager with one notice where it cannot work)")
    threads: int | None = option(
        1, "torch CPU threads (null: torch's choice; 1 suits a shared machine, docs/measured.md)", ge=1
    )
    deterministic: bool = Field(
        False, description="torch deterministic algorithms (slower; CPU runs are reproducible anyway)"
    )
    resume: bool = option(False, "continue from <out>/last.ckpt when it exists")
    max_train_batches: int | None = option(
        None, "at most this many batches per training epoch, for tiny runs (default: all)", ge=1
    )
    max_val_batches: int | None = option(
        None, "at most this many validation batches, for tiny runs (default: all)", ge=1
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
    def out_dir(self) -> Path:
        return Path(self.out or default_out(self.preset, self.exp.name, self.seed))


def default_out(preset: str, experiment: str, seed: int) -> str:
    """Where the default pipeline keeps one training: ``checkpoints/<preset>/<experiment>/seed<seed>``."""
    return f"checkpoints/{preset}/{experiment}/{seed_folder(seed)}"
