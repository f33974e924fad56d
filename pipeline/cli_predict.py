"""``croptrail predict``: a trained model over recordings, streaming, into predictions.zarr (+ overlay MCAP, video)."""

from __future__ import annotations

import os
from typing import Any

from pipeline.context import stage_context
from pipeline.options import Common, config_options
from pipeline.params import param_value, read_params, stage_config, store_preset
from pipeline.summary import Summary, jsonable


@config_options("predict")
def predict(
    overrides: dict[str, Any],
    common: Common,
) -> None:
    """Run a trained model over recordings frame by frame (state carried) into predictions.zarr, MCAP and video."""
    # One small frame at a time: with more than one torch thread, OpenMP threads that spin-wait between the many
    # tiny ops collapse on a loaded machine (ST-Atte 128x96 on 2 threads: 5.8 frames/s at load 5.4), passive waiting
    # does not (44 at load 3.7) but halves the idle-machine speed (30 vs 62 frames/s at load 1; with the default
    # one thread the policy makes no difference). Robustness first; set OMP_WAIT_POLICY to choose. Before torch.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from pipeline.predict_bag import predict_on_bag
    from stages import predict as stage

    overrides = dict(overrides)
    model, preset, bag, raw = (overrides.get(k) for k in ("model", "preset", "bag", "raw"))
    if model is None and param_value("predict", "model", common.params) is None and bag is None:
        # the pipeline's model of the store's own preset (extract recorded it in raw.zarr): --raw alone picks it
        overrides["preset"] = store_preset("predict", preset, common.params, raw) if raw is not None else preset
    values, _ = read_params(common.params)
    section = values.get("predict") or {}
    for name in ("extract", "refine"):  # a bag is extracted and refined with the pipeline's own parameters
        if bag is not None and name not in section and values.get(name):
            overrides[name] = dict(values[name])
    config = stage_config("predict", stage.PredictConfig, common.params, overrides)
    with stage_context(workers=None if bag is not None else 1) as ctx:  # the model runs in this process
        summary = predict_on_bag(config, ctx)
    predict_summary(summary, config.report).emit(common.as_json)


def predict_summary(summary: Any, report: str | None = None) -> Summary:
    """The predict summary (``stages.predict.PredictSummary``): a row per recording, the rate, the mode comparison."""
    c = summary.comparison
    shown = Summary(
        {
            "command": "predict",
            "out": summary.out,
            "mcap": summary.mcap,
            "video": summary.video,
            "model": summary.model,
            "model_name": summary.model_name,
            "pose_source": summary.pose_source,
            "device": summary.device,
            "size": list(summary.size),
            "frames": summary.frames,
            "frames_per_second": summary.frames_per_second,
            "seconds": summary.seconds,
            "recordings": [{**jsonable(r), "frames_per_second": r.frames_per_second} for r in summary.recordings],
            "comparison": None if c is None else c.to_json(),
            "report": report if c is not None else None,
        }
    )
    registered = summary.pose_source is not None
    shown.table(
        f"{summary.model_name} ({summary.model}) on {summary.device} -> {summary.out}",
        ("recording", "frames", "frames/s", "Δ ms/frame", "pairs without pose"),
        [
            [
                r.name,
                str(r.frames),
                f"{r.frames_per_second:.1f}",
                f"{1000 * r.registration_seconds / max(1, r.frames):.1f}",
                str(r.invalid_pairs) if registered else "-",
            ]
            for r in summary.recordings
        ],
    )
    source = "no Δ" if summary.pose_source is None else f"Δ from {summary.pose_source}"
    shown.line(
        f"{summary.frames} frame(s) at {summary.size[0]}x{summary.size[1]}, {source}, "
        f"{summary.frames_per_second:.1f} frames/s in {summary.seconds:.0f} s"
    )
    overlays = [p for p in (summary.mcap, summary.video) if p]
    if overlays:
        shown.line(f"overlays: {', '.join(overlays)}")
    if c is not None:
        shown.line(
            f"{c.metric} [%] on {c.images} {c.split} images, streaming vs the N={c.sequence_length} sequence mode "
            f"-> {report}"
        )
        shown.line(
            f"  streaming {100 * c.streaming.mean:.1f} [{100 * c.streaming.lo:.1f}, {100 * c.streaming.hi:.1f}], "
            f"sequence {100 * c.sequence.mean:.1f} [{100 * c.sequence.lo:.1f}, {100 * c.sequence.hi:.1f}], "
            f"difference {100 * c.difference.mean:+.1f} [{100 * c.difference.lo:+.1f}, {100 * c.difference.hi:+.1f}]"
        )
    shown.warnings.extend(summary.warnings)
    return shown
