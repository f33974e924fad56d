"""Parameters of ``croptrail predict``: which trained model runs over which recordings, with which pose source of Δ,
into which outputs."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from models.trained import seed_folder
from stages.options import option

#: Pose sources of Δ for ST models; ``none`` runs them with identity Δ (a warning says so).
Odometry = Literal["refined", "wheel", "gt", "kiss_icp", "rgbd_odom", "none"]
#: Input sides must be multiples of this (UNet: 4 poolings; DeepLabV3: output stride 16), as train's.
SIZE_DIVISOR = 16


class PredictConfig(BaseModel):
    """``croptrail predict``: a trained folder + recordings (raw.zarr [+ poses.zarr], or a bag) -> predictions.zarr
    [+ an overlay MCAP, an overlay video]."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    model: str | None = option(
        None,
        "trained folder (model.json, best.ckpt), e.g. checkpoints/field/st-atte-random-refined/seed0",
        metavar="PATH",
        show_default="with --preset: the pipeline's model",
    )
    preset: str | None = option(
        None,
        "no --model: the pipeline's checkpoints/<preset>/<predict.experiment>/seed<predict.seed>",
        metavar="PRESET",
    )
    experiment: str = Field("st-atte-random-refined", description="experiment of the default model (with preset)")
    seed: int = Field(0, ge=0, description="training seed of the default model (with preset)")
    bag: str | None = option(
        None,
        "a bag, ROS2 bag folder, .mcap or folder of those: extracted (and refined) to temporaries",
        metavar="PATH",
    )
    raw: str | None = option(None, "raw.zarr to predict on (instead of --bag)", metavar="PATH", store="read")
    poses: str | None = option(
        None, "poses.zarr of --raw (refined / kiss_icp / gt trajectories: their Δ)", metavar="PATH", store="read"
    )
    out: str | None = option(None, "output predictions.zarr (required)", metavar="PATH", store="write")
    mcap: str | None = option(
        None, "overlay MCAP for Foxglove (label mono8, colour overlay, camera info)", metavar="PATH"
    )
    video: str | None = option(None, "overlay video (H.264): RGB | prediction | confidence", metavar="PATH")
    odometry: Odometry | None = option(
        None,
        "pose source of Δ for ST models: refined, wheel, gt, kiss_icp, rgbd_odom or none (identity Δ) (default: the "
        "one the model was trained with)",
        metavar="SOURCE",
    )
    device: Literal["auto", "cpu", "cuda"] = option("auto", "auto, cpu or cuda", metavar="DEVICE")
    size: tuple[int, int] | None = option(
        None,
        "network input width x height, multiples of 16 (default: the training size, model.json)",
        form="size",
    )
    threads: int | None = option(1, "torch CPU threads (null: torch's choice; see train.threads)", ge=1)
    fps: float | None = Field(None, gt=0, description="video frame rate (default: from the camera stamps)")
    checkpoint: str = Field("best.ckpt", description="checkpoint file of the trained folder")
    recordings: list[str] | None = Field(None, description="recordings to predict (default: all of the raw store)")
    sequences: str | None = option(
        None,
        "sequences.zarr: with --split, predict the recordings of that split; with --report, compared against",
        metavar="PATH",
        store="read",
    )
    split: str | None = option(
        None, "predict only the recordings holding samples of this split (e.g. eval)", metavar="NAME"
    )
    registration: str | None = option(
        None, "registration.zarr for the sequence-mode comparison of an ST model", metavar="PATH", store="read"
    )
    report: str | None = option(
        None,
        "folder for modes.md/json: streaming vs the paper's N-frame sequence mode on --split",
        metavar="PATH",
    )
    bootstrap: int = Field(1000, ge=100, description="bootstrap resamples of the comparison's images")
    bootstrap_seed: int = 0
    confidence: float = Field(0.95, gt=0, lt=1, description="interval coverage of the comparison")
    from_bag: str | None = Field(
        None, description="provenance only: the bag the --raw / --poses temporaries were made from (predict --bag)"
    )
    extract: dict[str, Any] = Field(
        default_factory=dict, description="extract parameters for --bag (the CLI passes params' extract section)"
    )
    refine: dict[str, Any] = Field(
        default_factory=dict, description="refine parameters for --bag (the CLI passes params' refine section)"
    )

    @property
    def model_folder(self) -> str | None:
        """--model, else the default pipeline's folder of ``experiment`` and ``seed`` for ``preset``."""
        if self.model is not None or self.preset is None:
            return self.model
        return f"checkpoints/{self.preset}/{self.experiment}/{seed_folder(self.seed)}"

    @field_validator("size", mode="before")
    @classmethod
    def _size_list(cls, value: Any) -> Any:
        return tuple(value) if isinstance(value, list) else value  # YAML gives lists

    @field_validator("size")
    @classmethod
    def _size(cls, value: tuple[int, int] | None) -> tuple[int, int] | None:
        if value is None:
            return value
        w, h = value
        if w <= 0 or h <= 0 or w % SIZE_DIVISOR or h % SIZE_DIVISOR:
            raise ValueError(
                f"network input {w}x{h} does not work: both sides must be positive multiples of {SIZE_DIVISOR} "
                f"(UNet's 4 poolings, DeepLabV3's output stride), e.g. {max(16, w // 16 * 16)}x{max(16, h // 16 * 16)}"
            )
        return value
