"""``croptrail predict --bag``: three stages composed here, not inside predict: extract the bag to a
temporary raw store, refine that when Δ needs the refined (or kiss-icp) trajectory, run predict on the temporaries,
and remove them afterwards, also on error. The predict stage itself reads stores only."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from data_schema.errors import pydantic_message
from data_schema.storage.location import is_remote, normalize
from models.trained import is_registered, read_meta
from stages.extract import ExtractConfig
from stages.extract import run as extract
from stages.predict import PredictConfig, PredictError, PredictSummary
from stages.predict import run as predict
from stages.predict.run import check_request
from stages.refine import RefineConfig
from stages.refine import run as refine
from stages.runtime import StageContext

#: Pose sources that only a poses store holds: a bag is refined for them.
REFINED_SOURCES = ("refined", "kiss_icp")


def predict_on_bag(config: PredictConfig, ctx: StageContext | None = None) -> PredictSummary:
    """predict with ``config.bag`` as its recordings: what ``croptrail predict --bag`` runs."""
    ctx = ctx or StageContext.inline()
    if config.bag is None:
        return predict(config, ctx)
    model_folder, out = check_request(config)
    if config.report is not None:
        raise PredictError(
            "--report compares streaming with the paper's sequence mode on the samples of sequences.zarr: pass "
            "--raw with its --sequences (and --registration for ST models), not --bag."
        )
    meta = read_meta(model_folder)  # a TrainedModelError says what to do
    with _extracted(config, out, _needs_poses(config, meta), ctx) as (raw, poses):
        return predict(config.model_copy(update={"bag": None, "raw": raw, "poses": poses, "from_bag": config.bag}), ctx)


def _needs_poses(config: PredictConfig, meta: dict[str, Any]) -> bool:
    """Whether Δ comes from a trajectory only refine computes (the stage picks the same source: --odometry, else
    the model's training one)."""
    if not is_registered(str(meta["model"])):
        return False
    trained = meta.get("odometry")
    return (config.odometry or (str(trained) if trained else "refined")) in REFINED_SOURCES


@contextmanager
def _extracted(config: PredictConfig, out: str, refined: bool, ctx: StageContext) -> Iterator[tuple[str, str | None]]:
    """``(raw, poses)``: the bag's extract (and refine) in a temporary folder beside ``out``, removed afterwards."""
    assert config.bag is not None
    if is_remote(out):  # the bag's stores are local temporaries whatever --out is
        tmp = Path(tempfile.mkdtemp(prefix=".predict.inputs-"))
    else:
        Path(normalize(out)).parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{Path(out).name}.inputs-", dir=Path(out).parent))
    try:
        raw = tmp / "raw.zarr"
        settings = {**config.extract, "inputs": [config.bag], "out": str(raw)}
        extract(_stage_config(ExtractConfig, "extract", settings), ctx)
        poses = None
        if refined:
            poses = tmp / "poses.zarr"
            refine_settings = {**config.refine, "raw": str(raw), "out": str(poses), "report": None}
            refine(_stage_config(RefineConfig, "refine", refine_settings), ctx)
        yield str(raw), None if poses is None else str(poses)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _stage_config(model: type[Any], section: str, values: dict[str, Any]) -> Any:
    try:
        config: BaseModel = model.model_validate(values)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {pydantic_message(e)}" for e in exc.errors())
        raise PredictError(f"predict's {section} parameters do not validate: {problems}.") from None
    return config
