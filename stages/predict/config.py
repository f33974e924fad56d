"""Parameters of ``croptrail predict``: which trained model runs over which recordings, with which pose source of Δ,
into which outputs."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from models.trained import seed_folder

#: Pose sources of Δ for ST models; ``none`` runs them with identity Δ (a warning says so).
Odometry = Literal["refined", "wheel", "gt", "kiss_icp", "rgbd_odom", "none"]
#: Input sides must be multiples of this (UNet: 4 poolings; DeepLabV3: output stride 16), as train's.
SIZE_DIVISOR = 16


class PredictConfig(BaseModel):
    """``croptrail predict``: a trained folder + recordings (raw.zarr [+ poses.zarr], or a bag) -> predictions.zarr
    [+ an overlay MCAP, an overlay video]."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    model: str | None = Field(
        None, description="trained folder (model.json, best.ckpt), e.g. checkpoints/field/st-atte-random-refined/seed0"
    )
    preset: str | None = Field(
        None, description="with no --model: the default pipeline's checkpoints/<preset>/<experiment>/seed<seed>"
    )
    experiment: str = Field("st-atte-random-refined", description="experiment of the default model (with preset)")
    seed: int = Field(0, ge=0, description="training seed of the default model (with preset)")
    raw: str | None = Field(None, description="raw.zarr to predict on (or bag)")
    poses: str | None = Field(None, description="poses.zarr of that raw store (refined / kiss_icp / gt trajectories)")
    bag: str | None = Field(
        None, description="a bag, ROS2 bag folder, .mcap or folder of those: extracted (and refined) to temporaries"
    )
    out: str | None = Field(None, description="output predictions.zarr")
    mcap: str | None = Field(None, description="overlay MCAP for Foxglove (label mono8, colour overlay, camera info)")
    video: str | None = Field(None, description="overlay video (H.264): RGB | prediction | confidence")
    odometry: Odometry | None = Field(
        None,
        description="pose source of Δ for ST models (default: the one the model was trained with); none = identity Δ",
    )
    device: Literal["auto", "cpu", "cuda"] = "auto"
    size: tuple[int, int] | None = Field(
        None, description="network input (width, height) (default: the training size, model.json)"
    )
    threads: int | None = Field(1, ge=1, description="torch CPU threads (null: torch's choice; see train.threads)")
    fps: float | None = Field(None, gt=0, description="video frame rate (default: from the camera stamps)")
    checkpoint: str = Field("best.ckpt", description="checkpoint file of the trained folder")
    recordings: list[str] | None = Field(None, description="recordings to predict (default: all of the raw store)")
    sequences: str | None = Field(
        None, description="sequences.zarr: with `split`, predict the recordings of that split; with `report`, compare"
    )
    split: str | None = Field(None, description="predict only the recordings holding samples of this split (eval)")
    registration: str | None = Field(None, description="registration.zarr of the sequence-mode comparison (ST models)")
    report: str | None = Field(
        None, description="folder for modes.{md,json}: streaming vs the paper's N-frame sequence mode on `split`"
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
