"""Parameters of ``croptrail register``: which stores, which pose sources and spacing modes, where to compute."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from data_schema.spec import POSE_SOURCES
from stages.options import option


class RegisterConfig(BaseModel):
    """``croptrail register``: raw + poses + sequences -> registration.zarr."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    raw: str = option("data/raw.zarr", "input raw.zarr (croptrail extract)", metavar="PATH", store="read", layout="raw")
    poses: str = option(
        "data/poses.zarr", "input poses.zarr (croptrail refine)", metavar="PATH", store="read", layout="poses"
    )
    sequences: str = option(
        "data/sequences.zarr",
        "input sequences.zarr (croptrail sequences)",
        metavar="PATH",
        store="read",
        layout="sequences",
    )
    out: str = option(
        "data/registration.zarr", "output registration.zarr", metavar="PATH", store="write", layout="registration"
    )
    sources: list[str] | None = option(
        None,
        "pose sources, comma-separated, of wheel, refined, kiss_icp, rgbd_odom, gt (default: every one the poses "
        "store holds)",
    )
    spacings: list[str] | None = option(None, "spacing modes of sequences.zarr, comma-separated (default: all)")
    device: Literal["cpu", "cuda", "auto"] = option(
        "cpu", "where Δ is computed: cpu, cuda or auto (cuda when available). With cuda use --workers 1"
    )
    batch_pairs: int | None = Field(
        None,
        ge=1,
        le=1024,
        description="frame pairs per torch call; default 1 on the CPU (a 640x480 pair's temporaries stay in the "
        "cache: ~2x the rate of batch 8), 16 on CUDA (~40 MB of GPU memory per pair)",
    )
    shard_samples: int = Field(8, ge=1, le=1024, description="samples per shard file and per parallel job")
    torch_threads: int | None = Field(
        None, ge=1, description="torch threads per worker (default 1 in a pool, all inline)"
    )

    @field_validator("sources")
    @classmethod
    def _sources(cls, value: list[str] | None) -> list[str] | None:
        if value is None:
            return value
        if not value:
            raise ValueError(f"sources must name at least one of {', '.join(POSE_SOURCES)} (or be left out)")
        unknown = [s for s in value if s not in POSE_SOURCES]
        if unknown:
            raise ValueError(f"unknown pose source(s) {unknown}; poses.zarr sources are {', '.join(POSE_SOURCES)}")
        if len(set(value)) != len(value):
            raise ValueError(f"sources lists a pose source twice: {value}")
        return value
