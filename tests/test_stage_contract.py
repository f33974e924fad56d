"""One stage contract: ``run(config, ctx)`` everywhere, the CLI's context, explicit command registration, and
one rule for the stores train and evaluate read."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import os
from concurrent.futures import Executor, ProcessPoolExecutor

import pytest

from pipeline.app import new_app
from pipeline.cli import COMMANDS, app, build_app
from pipeline.context import stage_context
from stages.runtime import InlineExecutor, InputStores, NullProgress, StageContext, input_stores, preset_store

STAGES = (
    "simulate",
    "extract",
    "refine",
    "sequences",
    "register",
    "train",
    "evaluate",
    "robustness",
    "nuisances",
    "predict",
)
HELP_ORDER = [
    "info",
    "simulate",
    "extract",
    "sequences",
    "register",
    "refine",
    "train",
    "evaluate",
    "robustness",
    "nuisances",
    "predict",
    "copy",
]


# ------------------------------------------------------------------------------------------ run(config, ctx)
@pytest.mark.parametrize("stage", STAGES)
def test_every_stage_runs_as_run_config_ctx(stage: str) -> None:
    run = importlib.import_module(f"stages.{stage}").run
    params = list(inspect.signature(run).parameters.values())
    assert [p.name for p in params] == ["config", "ctx"], stage
    assert params[1].default is None  # library use: run(config) runs inline and silently


def test_inline_context_for_libraries_and_tests() -> None:
    ctx = StageContext.inline()
    assert isinstance(ctx.executor, InlineExecutor) and isinstance(ctx.progress, NullProgress)
    assert (ctx.workers, ctx.device, ctx.progress_bar) == (1, "auto", False)
    with pytest.raises(dataclasses.FrozenInstanceError):
        ctx.workers = 4  # type: ignore[misc]  # the point: a stage cannot change how it is run
    shown = NullProgress()
    assert StageContext.inline(shown, device="cpu").progress is shown
    assert StageContext.inline(device="cpu").device == "cpu"


def test_the_cli_context_carries_the_executor_it_made_and_its_worker_count() -> None:
    with stage_context(workers=1, progress=NullProgress()) as ctx:
        assert isinstance(ctx.executor, InlineExecutor) and ctx.workers == 1
    with stage_context(workers=2, progress=NullProgress(), progress_bar=True) as ctx:
        assert isinstance(ctx.executor, ProcessPoolExecutor) and ctx.workers == 2 and ctx.progress_bar
        assert ctx.executor.submit(os.getpid).result() != os.getpid()


@pytest.mark.parametrize(("executor", "workers", "expected"), [("inline", 1, 0), ("pool", 2, None), ("pool", 0, 1)])
def test_refine_divides_the_cores_by_the_context_workers(executor: str, workers: int, expected: int | None) -> None:
    from stages.refine.run import _threads_per_job

    pool: Executor = InlineExecutor() if executor == "inline" else ProcessPoolExecutor(1)
    try:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        threads = _threads_per_job(StageContext(pool, NullProgress(), workers=workers))
        # inline: every core (0 = Open3D's default); a local pool: cores / workers; a remote cluster (0): 1
        assert threads == (max(1, cores // workers) if expected is None else expected)
    finally:
        pool.shutdown()


# ------------------------------------------------------------------------------------- explicit registration
def test_commands_are_registered_explicitly_in_the_listed_order() -> None:
    assert [getattr(c.callback, "__name__", None) for c in app.registered_commands] == HELP_ORDER
    assert [c.__name__ for c in COMMANDS] == HELP_ORDER
    assert new_app().registered_commands == []  # importing every command module registered nothing
    only = build_app([COMMANDS[0]])
    assert [getattr(c.callback, "__name__", None) for c in only.registered_commands] == ["info"]


# -------------------------------------------------------------------------------- train's and evaluate's stores
def test_the_one_default_path_rule() -> None:
    preset = {k: preset_store("field", k) for k in ("raw", "sequences", "registration")}
    assert input_stores("field") == InputStores(preset["raw"], preset["sequences"], preset["registration"])
    # a store named explicitly: the others of raw/sequences still default, registration does not
    assert input_stores("field", raw="r.zarr") == InputStores("r.zarr", preset["sequences"], None)
    assert input_stores("field", sequences="s.zarr") == InputStores(preset["raw"], "s.zarr", None)
    # a registration named is always used
    assert input_stores("field", raw="r.zarr", registration="g.zarr").registration == "g.zarr"
    assert input_stores("glasshouse", registration="g.zarr") == InputStores(
        "data/glasshouse/raw.zarr", "data/glasshouse/sequences.zarr", "g.zarr"
    )


@pytest.mark.parametrize(
    "given",
    [
        {},
        {"raw": "r.zarr"},
        {"sequences": "s.zarr"},
        {"raw": "r.zarr", "registration": "g.zarr"},
        {"registration": "g.zarr"},
    ],
)
def test_train_and_evaluate_default_their_stores_alike(given: dict[str, str]) -> None:
    from stages.evaluate import EvaluateConfig
    from stages.train import TrainConfig

    train = TrainConfig.model_validate({"preset": "glasshouse", **given})
    evaluate = EvaluateConfig.model_validate({"preset": "glasshouse", **given})
    expected = input_stores("glasshouse", **given)
    for config in (train, evaluate):
        assert (config.raw_path, config.sequences_path, config.registration_path) == (
            expected.raw,
            expected.sequences,
            expected.registration,
        )
