"""Parameters of ``croptrail sequences`` (paper §IV "Frames Sequencing", Eq. 8).

Defaults are the paper's: N = 5 frames per sample, regular spacing (δ = 1) and random spacing with
δ ~ U{1..6}. The authors draw one random sequence per labelled frame; several seeded variants per
labelled frame are offered because random spacing is a data augmentation.
"""

from __future__ import annotations

import math
import re
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from stages.options import option

#: The default split (params.yaml's): 4 whole eval recordings, 1 for validation, the rest for training.
DEFAULT_COUNTS: dict[str, int | Literal["rest"]] = {"train": "rest", "val": 1, "eval": 4}

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class SpacingMode(_Strict):
    """One spacing mode: frame gaps δ drawn uniformly from {1..delta_max} (delta_max 1 = regular spacing)."""

    delta_max: int = Field(ge=1, le=1000, description="largest gap between consecutive frames (paper: 6 for random)")
    variants: int = Field(1, ge=1, le=100, description="seeded draws per labelled frame (1 for regular spacing)")

    @model_validator(mode="after")
    def _check(self) -> SpacingMode:
        if self.delta_max == 1 and self.variants > 1:
            raise ValueError("delta_max 1 (regular spacing) has a single possible sequence; variants must be 1")
        return self


class SplitConfig(_Strict):
    """How labelled frames are split into train / val / eval.

    ``by: recording`` assigns whole recordings (no frame of one recording in two splits: no leakage
    between neighbouring, nearly identical frames), in a seeded order: either ``fractions`` of the recordings
    per split, or ``counts``, a number of recordings per split with at most one split taking the ``rest``
    (e.g. ``{train: rest, val: 1, eval: 4}``: an eval split of four whole recordings however many there are).
    ``by: list`` takes the assignment from ``lists`` (e.g. the image sets a published data set ships):
    each entry is a recording name (all its labelled frames), ``name#<frame index>`` or
    ``name@<camera stamp in ns>`` (one labelled frame).
    """

    by: Literal["recording", "list"] = "recording"
    fractions: dict[str, float] | None = Field(
        None,
        description="share of the recordings per split (default "
        "train 0.7, val 0.15, eval 0.15 unless counts are given)",
    )
    counts: dict[str, int | Literal["rest"]] | None = Field(
        default_factory=lambda: dict(DEFAULT_COUNTS),
        description="recordings per split, at most one 'rest' (instead of fractions)",
    )
    lists: dict[str, list[str]] | None = None
    unlisted: Literal["error", "drop"] = Field(
        "error", description="labelled frames no list names: an error, or left out"
    )

    @model_validator(mode="before")
    @classmethod
    def _one_rule(cls, data: Any) -> Any:
        """The default counts give way to fractions or lists that are given (one set of defaults, params.yaml's)."""
        other_rule = isinstance(data, dict) and (data.get("fractions") is not None or data.get("by") == "list")
        if other_rule and "counts" not in data:
            return {**data, "counts": None}
        return data

    @field_validator("fractions")
    @classmethod
    def _fractions(cls, value: dict[str, float] | None) -> dict[str, float] | None:
        if value is None:
            return value
        if not value:
            raise ValueError("fractions needs at least one split")
        for name, f in value.items():
            if not _NAME.match(name):
                raise ValueError(f"split name {name!r} must be letters, digits, '_', '-', '.'")
            if not (0 <= f <= 1):
                raise ValueError(f"fraction of split {name!r} must be in [0, 1], got {f}")
        if not math.isclose(sum(value.values()), 1.0, abs_tol=1e-6):
            raise ValueError(f"split fractions must sum to 1, got {sum(value.values())}")
        return value

    @field_validator("counts")
    @classmethod
    def _counts(cls, value: dict[str, int | str] | None) -> dict[str, int | str] | None:
        if value is None:
            return value
        if not value:
            raise ValueError("counts needs at least one split, e.g. {train: rest, val: 1, eval: 4}")
        for name, n in value.items():
            if not _NAME.match(name):
                raise ValueError(f"split name {name!r} must be letters, digits, '_', '-', '.'")
            if n != "rest" and (not isinstance(n, int) or n < 0):
                raise ValueError(f"counts[{name!r}] must be a number of recordings >= 0 or 'rest', got {n!r}")
        rest = [k for k, n in value.items() if n == "rest"]
        if len(rest) > 1:
            raise ValueError(f"counts: only one split can take the rest of the recordings, but {rest} all say 'rest'")
        return value

    @model_validator(mode="after")
    def _check(self) -> SplitConfig:
        if self.fractions is not None and self.counts is not None:
            raise ValueError("splits.fractions and splits.counts both given: split the recordings by one or the other")
        if self.by == "recording" and self.fractions is None and self.counts is None:
            object.__setattr__(self, "fractions", {"train": 0.7, "val": 0.15, "eval": 0.15})
        if self.by == "list":
            if not self.lists:
                raise ValueError("splits.by 'list' needs splits.lists: {split: [recording, recording#frame, ...]}")
            for name in self.lists:
                if not _NAME.match(name):
                    raise ValueError(f"split name {name!r} must be letters, digits, '_', '-', '.'")
        elif self.lists is not None:
            raise ValueError("splits.lists is only used with splits.by 'list'")
        if len(self.names) > 255:
            raise ValueError("at most 255 splits")
        return self

    @property
    def names(self) -> list[str]:
        if self.by == "list" and self.lists:
            return list(self.lists)
        return list(self.counts) if self.counts is not None else list(self.fractions or {})


class SequencesConfig(_Strict):
    """``croptrail sequences``: raw.zarr -> sequences.zarr."""

    raw: str = option("data/raw.zarr", "input raw.zarr (croptrail extract)", metavar="PATH", store="read", layout="raw")
    out: str = option("data/sequences.zarr", "output sequences.zarr", metavar="PATH", store="write", layout="sequences")
    length: int = option(5, "frames per sample, N (paper: 5); the last one is labelled", ge=2, le=1000)
    spacings: dict[str, SpacingMode] = Field(
        default_factory=lambda: {"regular": SpacingMode(delta_max=1), "random": SpacingMode(delta_max=6, variants=1)},
        description="spacing modes by name; each becomes one group of sequences.zarr",
    )
    seed: int = option(0, "seed of every random draw (spacing gaps, split order)", ge=0)
    start: Literal["clamp", "drop"] = option(
        "clamp", "samples reaching before the recording's first frame: clamp (indices at 0) or drop (them)"
    )
    splits: SplitConfig = SplitConfig()

    @field_validator("spacings")
    @classmethod
    def _spacings(cls, value: dict[str, SpacingMode]) -> dict[str, SpacingMode]:
        if not value:
            raise ValueError("at least one spacing mode is needed (e.g. regular: {delta_max: 1})")
        for name in value:
            if not _NAME.match(name):
                raise ValueError(
                    f"spacing name {name!r} must be letters, digits, '_', '-', '.' (it names a zarr group)"
                )
        return value
