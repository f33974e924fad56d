"""Parameters of ``croptrail robustness``: which trained ST models are tested with which registration.

Each ST experiment (trained on ``spacing`` with its own odometry) is scored on the eval split with Δ from every
pose source of the registration store (``sources``; the one it was trained with among them) and with the controls
(``controls``: identity, shuffled); the ``baselines`` (T and still-image models) are scored as they are. Every
score and difference carries the two-level interval over seeds and eval recordings of the claims (the shared
scoring core, ``models.trained.scoring``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from models.trained import check_seeds
from stages.options import model_input_options, option
from stages.runtime import ReadsModelStores, preset_store

#: The controls of the test: the two of ``models.trained.controls`` and the plane (a flat scene, the poses' motion).
TestControl = Literal["identity", "shuffled", "plane"]
TEST_CONTROLS: tuple[TestControl, ...] = ("identity", "shuffled", "plane")


#: raw, sequences and registration: the rule of train and evaluate (stages.options, stages.runtime.input_stores).
MODEL_INPUTS = model_input_options()


class RobustnessConfig(ReadsModelStores, BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    preset: Literal["field", "glasshouse"] = option(
        "field", "field or glasshouse: metric and default paths", metavar="PRESET"
    )
    experiments: list[str] = option(
        ["st-atte-random-refined"], "ST experiments to test with the registration swapped, comma-separated"
    )
    baselines: list[str] = option(
        ["t-atte-random", "unet-random"],
        "T and still-image experiments, scored as trained and shown as flat lines: T models (no Δ) and the "
        "still-image baseline",
    )
    seeds: list[int] = Field(default_factory=lambda: [0], description="seeds of every experiment (train.seeds)")
    sources: list[str] | None = option(
        None,
        "pose sources of the test-time Δ, registration.zarr's (default: every one the registration store holds)",
    )
    controls: list[TestControl] = Field(
        default_factory=lambda: list(TEST_CONTROLS),
        description="identity (no motion), shuffled (another sample's Δ) and plane (Δ of the noise_source poses over "
        "a flat scene at the median depth: right motion, no parallax)",
    )
    shuffle_seed: int = Field(0, ge=0, description="seed of the derangement that gives each sample another's Δ")
    pose_noise: list[tuple[float, float]] = Field(
        default_factory=lambda: [(0.01, 0.5), (0.04, 2.0)],
        description="noise levels [translation sigma m, yaw sigma deg] per frame pose, each a test-time Δ computed "
        "from noise_source's poses plus that noise ([] = none); the two by default span the wheel and refine errors "
        "of benchmarks/bench_refine*.py (the benchmark profile adds 5 mm / 0.25 deg and 2 cm / 1 deg)",
    )
    noise_source: str = Field("gt", description="the poses the noise is added to (refined where there is no gt)")
    noise_seed: int = Field(0, ge=0, description="seed of the pose noise (the same draws for every model)")
    poses: str | None = option(
        None, "input poses.zarr: the Δ from noise-injected poses (default data/<preset>/poses.zarr)", metavar="PATH"
    )
    spacing: str = "random"
    split: str = "eval"
    raw: str | None = MODEL_INPUTS[0]
    sequences: str | None = MODEL_INPUTS[1]
    registration: str | None = MODEL_INPUTS[2]
    checkpoints: str | None = option(
        None, "folder of <experiment>/seed<k> trained folders (default checkpoints/<preset>)", metavar="PATH"
    )
    out: str | None = option(None, "report folder (default reports/robustness/<preset>)", metavar="PATH")
    bootstrap: int = Field(1000, ge=100)
    bootstrap_seed: int = 0
    confidence: float = Field(0.95, gt=0, lt=1)
    block_frames: int | None = Field(None, ge=1, description="eval resampling unit (default: whole recordings)")
    batch_size: int = Field(8, ge=1, le=256)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    threads: int | None = Field(1, ge=1, description="torch CPU threads (null: torch's choice)")

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, value: list[int]) -> list[int]:
        return check_seeds(value, "robustness.seeds")

    @field_validator("pose_noise", mode="before")
    @classmethod
    def _noise_pairs(cls, value: Any) -> Any:
        return [tuple(v) if isinstance(v, list) else v for v in value] if isinstance(value, list) else value

    @field_validator("pose_noise")
    @classmethod
    def _noise(cls, value: list[tuple[float, float]]) -> list[tuple[float, float]]:
        for sigma_t, sigma_yaw in value:
            if not (math.isfinite(sigma_t) and math.isfinite(sigma_yaw)) or sigma_t < 0 or sigma_yaw < 0:
                raise ValueError(
                    f"pose_noise [{sigma_t}, {sigma_yaw}]: give [translation sigma in m, yaw sigma in deg], both "
                    "finite and >= 0"
                )
        return value

    @field_validator("experiments")
    @classmethod
    def _experiments(cls, value: list[str]) -> list[str]:
        if not value:
            raise ValueError("robustness.experiments must name at least one ST experiment")
        bad = [name for name in value if not name.startswith("st-")]
        if bad:
            raise ValueError(f"robustness.experiments {bad} are not ST experiments (st-gru-..., st-atte-...)")
        return value

    @property
    def poses_path(self) -> str | None:
        """--poses, else the preset's when neither raw nor sequences is given (a layout of one's own names it)."""
        if self.poses is not None:
            return self.poses
        return None if self.raw or self.sequences else preset_store(self.preset, "poses")

    @property
    def checkpoints_dir(self) -> Path:
        return Path(self.checkpoints or f"checkpoints/{self.preset}")

    @property
    def out_dir(self) -> Path:
        return Path(self.out or f"reports/robustness/{self.preset}")
