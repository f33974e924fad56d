"""Refine and register over generated valid parameter combinations: each run succeeds or fails with a CroptrailError.

The strategies are read off the pydantic config models (:func:`config_strategy`): a ``Literal`` field draws one
of its choices, a bool either value, a number a value inside the bounds its ``Field`` declares (edges, tiny and
huge values included), a list of Literals a non-empty subset, a nested model a dict of its own fields. Drawn
combinations that the model's validators refuse are skipped: only valid configs are run. The inputs are one
tiny simulated recording (64x64, 9 frames) built once per module; every example writes a fresh output.
"""

from __future__ import annotations

import math
import os
import shutil
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import annotated_types as at
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError
from reg_helpers import write_poses_from_raw

from data_schema.errors import CroptrailError
from data_schema.spec import POSE_SOURCES
from stages.refine import RefineConfig
from stages.refine import run as refine
from stages.register import RegisterConfig
from stages.register import run as register

#: Deterministic (derandomize: the examples depend only on the test's code) and database-free;
#: CROPTRAIL_FUZZ_EXAMPLES runs more of them (a longer search, same order).
FUZZ = settings(
    max_examples=int(os.environ.get("CROPTRAIL_FUZZ_EXAMPLES", "15")),
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)

#: Per-field caps where the validators allow values that only cost time here (dotted field paths).
REFINE_CAPS: dict[str, st.SearchStrategy[Any]] = {
    "chunk_frames": st.integers(2, 40),
    "iterations": st.lists(st.integers(1, 12), min_size=1, max_size=6),
    "fine_iterations": st.lists(st.integers(1, 6), max_size=4),
    "icp.iterations": st.integers(1, 30),
    "graph.max_iterations": st.integers(1, 200),
    "graph.gaps": st.none() | st.lists(st.integers(2, 30), max_size=3),
    "graph.gap_stride": st.integers(1, 12),
    "kiss_icp.timeout_s": st.sampled_from([0.001, 30.0, 1800.0]),
}
#: The path fields: the tests give them.
REFINE_PATHS = ("raw", "out", "report")
REGISTER_PATHS = ("raw", "poses", "sequences", "out")
REGISTER_CAPS: dict[str, st.SearchStrategy[Any]] = {
    "sources": st.none() | st.lists(st.sampled_from(POSE_SOURCES), min_size=1, unique=True),
    # a spacing the sequences store lacks is a valid config and must be a clear error at run time
    "spacings": st.none() | st.lists(st.sampled_from(["regular", "random", "missing"]), min_size=0, unique=True),
    "torch_threads": st.none() | st.integers(1, 3),
}


# ------------------------------------------------------------------------------- strategies from the models


def _bounds(metadata: list[Any]) -> tuple[float | None, float | None, bool, bool]:
    """(low, high, low exclusive, high exclusive) from a field's annotated_types constraints."""
    low = high = None
    low_open = high_open = False
    for item in metadata:
        if isinstance(item, at.Ge):
            low = item.ge
        elif isinstance(item, at.Gt):
            low, low_open = item.gt, True
        elif isinstance(item, at.Le):
            high = item.le
        elif isinstance(item, at.Lt):
            high, high_open = item.lt, True
    return low, high, low_open, high_open


def _length(metadata: list[Any]) -> tuple[int, int | None]:
    low, high = 0, None
    for item in metadata:
        if isinstance(item, at.MinLen):
            low = item.min_length
        elif isinstance(item, at.MaxLen):
            high = item.max_length
    return low, high


def _number(kind: type, metadata: list[Any], default: Any) -> st.SearchStrategy[Any]:
    low, high, low_open, high_open = _bounds(metadata)
    if kind is int:
        lo = int(low) + int(low_open) if low is not None else -100
        hi = int(high) - int(high_open) if high is not None else max(lo + 100, int(default or 0) * 4)
        return st.integers(lo, hi)
    # floats: anywhere in the allowed range, its edges, tiny and huge values (infinity is refused by the models)
    lo = float(low) if low is not None else -1e6
    hi = float(high) if high is not None else max(10.0 * abs(float(default or 1.0)), lo + 1.0)
    special = [v for v in (lo, hi, float(default), 1e-9, 1e9) if _inside(v, low, high, low_open, high_open)]
    inner = st.floats(lo, hi, exclude_min=low_open, exclude_max=high_open, allow_nan=False)
    return inner | st.sampled_from(special)


def _inside(value: float, low: Any, high: Any, low_open: bool, high_open: bool) -> bool:
    above = low is None or (value > low if low_open else value >= low)
    below = high is None or (value < high if high_open else value <= high)
    return above and below


def _for_type(annotation: Any, metadata: list[Any], default: Any, path: str, caps: dict[str, Any]) -> Any:
    if path in caps:
        return caps[path]
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(annotation) if a is not type(None)]
        inner = st.one_of(*(_for_type(a, metadata, default, path, caps) for a in options))
        return st.none() | inner if type(None) in typing.get_args(annotation) else inner
    if origin is Literal:
        return st.sampled_from(typing.get_args(annotation))
    if origin is list:
        (item,) = typing.get_args(annotation)
        low, high = _length(metadata)
        if typing.get_origin(item) is Literal:
            choices = typing.get_args(item)
            return st.lists(st.sampled_from(choices), min_size=max(low, 1 if low else 0), max_size=high, unique=True)
        return st.lists(_for_type(item, [], None, path, caps), min_size=low, max_size=high or 4)
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return config_strategy(annotation, caps, prefix=f"{path}.")
    if annotation is bool:
        return st.booleans()
    if annotation in (int, float):
        return _number(annotation, metadata, default)
    raise TypeError(f"no strategy for field {path}: {annotation!r}")


def config_strategy(
    model: type[BaseModel], caps: dict[str, Any], *, prefix: str = "", skip: tuple[str, ...] = ()
) -> st.SearchStrategy[dict[str, Any]]:
    """Keyword dicts for ``model``: each field left out (its default) or drawn from its declared type and bounds."""
    fields: dict[str, st.SearchStrategy[Any]] = {}
    for name, info in model.model_fields.items():
        if name in skip:
            continue
        fields[name] = _for_type(info.annotation, list(info.metadata), info.default, prefix + name, caps)
    return st.fixed_dictionaries({}, optional=fields)


def valid(model: type[BaseModel], **kwargs: Any) -> Any:
    """The config, or skip the example (a combination the validators refuse is not a run to try)."""
    try:
        return model(**kwargs)
    except ValidationError:
        assume(False)


# ------------------------------------------------------------------------------------------------- inputs


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """raw.zarr of one 64x64 simulated field recording (9 frames, IMU, ground truth), poses and sequences."""
    from stages.extract import ExtractConfig
    from stages.extract import run as extract
    from stages.sequences import SequencesConfig, SpacingMode
    from stages.sequences import run as draw_sequences
    from stages.simulate import SimulateConfig
    from stages.simulate import run as simulate

    base = tmp_path_factory.mktemp("fuzz-configs")
    sim = simulate(
        SimulateConfig(out=str(base / "bags"), recordings=1, duration=0.6, width=64, height=64, fps=15.0, label_every=3)
    )
    raw = base / "raw.zarr"
    extract(ExtractConfig(inputs=[sim.recordings[0].path], out=str(raw)))
    poses = write_poses_from_raw(raw, base / "poses.zarr", sources=POSE_SOURCES)
    sequences = base / "sequences.zarr"
    spacings = {"regular": SpacingMode(delta_max=1), "random": SpacingMode(delta_max=3)}
    one_split = {"fractions": {"train": 1.0, "val": 0.0, "eval": 0.0}}  # one recording: every sample in train
    draw_sequences(SequencesConfig(raw=str(raw), out=str(sequences), length=3, spacings=spacings, splits=one_split))
    return {"raw": raw, "poses": poses, "sequences": sequences, "base": base}


def runs_or_refuses(stage: Callable[[Any], Any], config: Any, out: Path) -> None:
    """The stage's run either succeeds (and writes ``out``) or raises a CroptrailError (and leaves no ``out``)."""
    shutil.rmtree(out, ignore_errors=True)
    try:
        stage(config)
    except CroptrailError:
        assert not out.exists(), f"a failed run left {out}"
        return
    assert out.exists(), f"a successful run wrote no {out}"


# -------------------------------------------------------------------------------------------------- tests


# .example() draws outside @given on purpose: this checks the strategies themselves, not the stages
@pytest.mark.filterwarnings("ignore::hypothesis.errors.NonInteractiveExampleWarning")
def test_strategies_cover_every_field_and_respect_the_bounds() -> None:
    """The generic strategy knows every field of both configs (a new field with an odd type fails here)."""
    for model, caps, paths in (
        (RefineConfig, REFINE_CAPS, REFINE_PATHS),
        (RegisterConfig, REGISTER_CAPS, REGISTER_PATHS),
    ):
        example = config_strategy(model, caps, skip=paths).example()
        assert set(example) <= set(model.model_fields)
    bounded = _number(int, [at.Ge(1), at.Le(8)], 4)
    assert all(1 <= bounded.example() <= 8 for _ in range(20))


@pytest.mark.slow
@FUZZ
@given(params=config_strategy(RefineConfig, REFINE_CAPS, skip=REFINE_PATHS), report=st.booleans())
def test_refine_over_valid_params_never_gives_a_traceback(stores: dict[str, Path], params: dict, report: bool) -> None:
    out = stores["base"] / "fuzz-poses.zarr"
    report_dir = stores["base"] / "fuzz-report" if report else None
    params.setdefault("kiss_icp", {}).setdefault("enabled", False)  # kiss-icp's subprocess only where drawn
    config = valid(
        RefineConfig, raw=str(stores["raw"]), out=str(out), report=str(report_dir) if report else None, **params
    )
    runs_or_refuses(refine, config, out)


def test_non_finite_numbers_are_refused_by_name() -> None:
    for params in (
        {"depth_trunc": math.inf},
        {"wheel_noise": {"translation_per_m": math.inf}},
        {"kiss_icp": {"timeout_s": math.nan}},
    ):
        with pytest.raises(ValidationError, match="finite number"):
            RefineConfig(**params)


def test_refine_without_polish_at_full_resolution_runs(stores: dict[str, Path]) -> None:
    """``polish: false`` with ``downscale: 1`` is a valid config and must run."""
    out = stores["base"] / "no-polish.zarr"
    summary = refine(
        RefineConfig(
            raw=str(stores["raw"]), out=str(out), report=None, polish=False, downscale=1, kiss_icp={"enabled": False}
        )
    )
    assert out.exists() and summary.recordings[0].pairs.edges.shape[0] > 0


@pytest.mark.slow
@FUZZ
@given(params=config_strategy(RegisterConfig, REGISTER_CAPS, skip=REGISTER_PATHS))
def test_register_over_valid_params_never_gives_a_traceback(stores: dict[str, Path], params: dict) -> None:
    out = stores["base"] / "fuzz-registration.zarr"
    config = valid(
        RegisterConfig,
        raw=str(stores["raw"]),
        poses=str(stores["poses"]),
        sequences=str(stores["sequences"]),
        out=str(out),
        **params,
    )
    runs_or_refuses(register, config, out)
