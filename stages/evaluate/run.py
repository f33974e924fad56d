"""The evaluate stage: trained folders -> eval-split confusion matrices -> Tables I-III (md + JSON), PNGs, DVC metrics.

Every listed experiment is evaluated once per seed (folder ``<checkpoints>/<experiment>/seed<k>``) on the spacing it
was trained on; the Table II experiments (trained on regular spacing) also on the Table I spacing (random). Every
sample's confusion matrix is kept (``per_image.npz``), so that the cells' bootstrap intervals over eval images
(``stages.evaluate.tables``) can be recomputed by anyone.

Guards, checked before anything is written: every model must have been trained on the very stores it is evaluated
with (the sequences store's fingerprint, whose splits decide which recordings are held out, and the raw store's
extract run); a split a model was trained or validated on is refused unless ``in_sample`` is set (the titles then
say so); the split must hold labelled frames. The report folder is written beside its destination and renamed into
place, so a failed run leaves the previous report intact.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from data_schema.dataset import SequenceSource
from data_schema.provenance import require_same_extract_run
from data_schema.raw import RawStore
from data_schema.registration import RegistrationStore
from data_schema.sequences import SequencesStore
from data_schema.storage.atomic import atomic_directory, atomic_write_text
from data_schema.store import read, software_version
from models.metrics import confusion_matrix
from models.trained import (
    MODEL_JSON,
    CachedDataset,
    check_classes,
    is_registered,
    is_still,
    load_trained,
    network_dataset,
    read_meta,
    rgb_resize_of,
    seed_folder,
)
from models.trained.curves import DVCLIVE, read_series
from models.trained.errors import ScoringError
from models.trained.inference import batches, predictions
from models.trained.provenance import trained_elsewhere
from models.trained.scoring import METRIC, Evaluation, SeedBlockBootstrap, Unit
from stages.evaluate import claims
from stages.evaluate.config import EvaluateConfig
from stages.evaluate.errors import EvaluateError
from stages.evaluate.figures import TrainingCurve, learning_curves, qualitative, table1_bars
from stages.evaluate.profile import compare_profile
from stages.evaluate.tables import TABLE1_MODELS, Tables, markdown, select
from stages.runtime import Progress, StageContext, check_store_preset

REPORT = "tables.md"
CLAIMS = "claims.md"
CLAIMS_JSON = "claims.json"
RESULTS = "results.json"
PER_IMAGE = "per_image.npz"
QUALITATIVE = "qualitative.png"
LEARNING_CURVES = "learning_curves.png"
BARS = "table1.png"


@dataclass
class EvaluateSummary:
    out: str
    metrics: str
    metric: str
    evaluations: dict[str, Evaluation]
    units: dict[str, Unit]
    tables: Tables
    seconds: float
    warnings: list[str] = field(default_factory=list)


@dataclass
class _Folder:
    name: str
    seed: int
    path: Path
    meta: dict[str, Any]

    @property
    def model(self) -> str:
        return str(self.meta["model"])


@dataclass
class _Scored:
    """Every evaluation of the run, and what the qualitative panel keeps of them."""

    evaluations: dict[str, Evaluation]
    panels: Any
    panel_inputs: dict[int, tuple[np.ndarray, np.ndarray, str]]
    panel_preds: dict[str, list[np.ndarray]]


def run(config: EvaluateConfig, ctx: StageContext | None = None) -> EvaluateSummary:
    """Evaluate every folder of ``config.experiments`` x ``config.seeds``; the executor is unused (torch runs here)."""
    ctx = ctx or StageContext.inline()
    started = time.perf_counter()
    metric = METRIC[config.preset]
    device = _device(ctx.device if config.device == "auto" else config.device)
    raw = RawStore.open(config.raw_path)
    check_store_preset(config.preset, raw, "the evaluation")
    sequences = SequencesStore.open(config.sequences_path)
    folders = _folders(config)
    _check_registration(config, folders, raw, sequences)  # one extract run's stores, with Δ where a model needs it
    todo = _units_todo(config, folders)  # (folder, test spacing): each on its own, Table II's also on the other
    _check_before_scoring(config, folders, raw, sequences, todo)
    if config.threads:
        torch.set_num_threads(config.threads)
    scored = _score(config, todo, sequences, device, ctx.progress)
    notes: list[str] = []
    tables, units = _tables(config, scored.evaluations, metric, notes)
    try:
        _write(
            config,
            tables,
            scored.evaluations,
            units,
            scored.panels,
            scored.panel_inputs,
            scored.panel_preds,
            notes,
            _curves(folders, metric),
        )
    except ScoringError as exc:
        raise EvaluateError(str(exc)) from None
    return EvaluateSummary(
        out=str(config.out_dir),
        metrics=str(config.metrics_path),
        metric=metric,
        evaluations=scored.evaluations,
        units=units,
        tables=tables,
        seconds=time.perf_counter() - started,
        warnings=notes,
    )


def _check_registration(
    config: EvaluateConfig, folders: list[_Folder], raw: RawStore, sequences: SequencesStore
) -> None:
    stores = [sequences.store]
    if any(f.meta["uses_registration"] for f in folders):
        if config.registration_path is None:
            raise EvaluateError(
                "the spatial-temporal models among the experiments need the cached registration (Δ) of the stores "
                f"they are evaluated on, and {config.raw_path} / {config.sequences_path} were named without one. Pass "
                "--registration (the output of `croptrail register` for these stores); only with neither --raw nor "
                "--sequences does it default to data/<preset>/registration.zarr."
            )
        stores.append(RegistrationStore.open(config.registration_path).store)
    require_same_extract_run(raw.store, *stores)


def _units_todo(config: EvaluateConfig, folders: list[_Folder]) -> list[tuple[_Folder, str]]:
    """Every folder on its own spacing; the temporal models trained on regular spacing also on the tables' spacing
    (Table II)."""
    todo = [(f, str(f.meta["spacing"])) for f in folders]
    todo += [
        (f, config.spacing)
        for f in folders
        if f.meta["spacing"] == config.regular and not is_still(f.model) and config.regular != config.spacing
    ]
    return todo


def _check_before_scoring(
    config: EvaluateConfig,
    folders: list[_Folder],
    raw: RawStore,
    sequences: SequencesStore,
    todo: list[tuple[_Folder, str]],
) -> None:
    """Every refusal before the first model runs: the split, the spacing modes, the folders and their stores."""
    splits = sequences.splits
    if config.split not in splits:
        raise EvaluateError(f"{sequences.path} has no split {config.split!r}; its splits are {', '.join(splits)}.")
    for spacing in sorted({s for _, s in todo}):
        if spacing not in sequences:
            raise EvaluateError(
                f"{sequences.path} has no spacing mode {spacing!r} (it has {', '.join(sorted(sequences.spacings))}); "
                "the evaluation needs it to test the models listed."
            )
        _check_labelled(sequences, spacing, config.split)
    for f in folders:
        _check_folder(f, config, raw)
    _check_stores(folders, raw, sequences)
    _check_split(folders, config)


def _score(
    config: EvaluateConfig,
    todo: list[tuple[_Folder, str]],
    sequences: SequencesStore,
    device: Any,
    progress: Progress,
) -> _Scored:
    """Run every (folder, spacing) over the split, keeping the panel frames of the first seed's Table I models."""
    datasets: dict[tuple[Any, ...], Dataset[dict[str, Any]]] = {}
    targets = {s: sequences.targets(s, config.split) for s in {s for _, s in todo}}
    scored = _Scored({}, _panel_positions(config, sequences, config.spacing), {}, {})
    panel_seed = config.seeds[0]
    for folder, spacing in todo:
        dataset = _dataset(datasets, config, folder, spacing)
        on_panel = spacing == config.spacing and folder.model in TABLE1_MODELS and folder.seed == panel_seed
        keep = scored.panels if on_panel else []
        ev, preds = _evaluate(
            folder, spacing, dataset, targets[spacing], config, device, keep, scored.panel_inputs, progress
        )
        scored.evaluations[ev.key] = ev
        if keep:
            scored.panel_preds[ev.unit_key] = preds
    return scored


def _tables(
    config: EvaluateConfig, evaluations: dict[str, Evaluation], metric: str, notes: list[str]
) -> tuple[Tables, dict[str, Unit]]:
    """Group the evaluations into units (an experiment over its seeds), the bootstrap over them, and the tables;
    ``notes`` gets what a reader must know about them."""
    grouped: dict[str, list[Evaluation]] = {}
    for ev in evaluations.values():
        grouped.setdefault(ev.unit_key, []).append(ev)
    units = {key: Unit(evs) for key, evs in grouped.items()}
    images = sorted({im for ev in evaluations.values() for im in ev.images})
    for unit in units.values():
        lacking = len(images) - len(set(unit.evaluations[0].images))
        if lacking:
            notes.append(
                f"{unit.key} was tested on {lacking} fewer image(s) than the others (start policy 'drop'?): "
                "its differences count those images as empty"
            )
    bootstrap = SeedBlockBootstrap(
        images, config.bootstrap, config.bootstrap_seed, config.confidence, metric, config.block_frames
    )
    notes.extend(_seed_notes(units))
    reason = bootstrap.undecidable_reason(len(config.seeds))
    if reason:
        notes.append(f"no claim can be decided from these tables: {reason}. Nothing is marked")
    tables = Tables(
        metric,
        config.preset,
        *select(units, config.spacing, config.regular, config.odometry, config.ablation_odometry),
        config.spacing,
        config.regular,
        config.odometry,
        config.ablation_odometry,
        bootstrap,
        split=config.split,
        in_sample=config.in_sample,
    )
    missing = [m for m in TABLE1_MODELS if m not in tables.table1]
    if missing:
        notes.append(
            f"Table I lacks {', '.join(missing)}: no listed experiment is such a model trained on "
            f"{config.spacing} spacing (ST models with {config.odometry} odometry)"
        )
    return tables, units


def _seed_notes(units: dict[str, Unit]) -> list[str]:
    """Differences are paired by seed: experiments with other seed lists are compared on the seeds they share."""
    lists = sorted({tuple(u.seeds) for u in units.values()}, key=len, reverse=True)
    if len(lists) < 2:
        return []
    groups = "; ".join(
        f"seeds {list(seeds)}: " + ", ".join(sorted(k for k, u in units.items() if tuple(u.seeds) == seeds))
        for seeds in lists
    )
    return [f"the experiments hold different seeds ({groups}); each difference uses the seeds both share"]


def _device(choice: str) -> torch.device:
    if choice == "cuda" and not torch.cuda.is_available():
        raise EvaluateError("device 'cuda' was asked for, but torch sees no CUDA GPU here. Use --device cpu (or auto).")
    return torch.device("cuda" if choice == "cuda" or (choice == "auto" and torch.cuda.is_available()) else "cpu")


def _train_command(config: EvaluateConfig, name: str, seed: int, path: Path) -> str:
    """The train command of one missing folder, keeping the store paths this evaluation was given."""
    parts = [f"croptrail train --preset {config.preset} --experiment {name} --seed {seed}"]
    for flag, value in (
        ("--raw", config.raw),
        ("--sequences", config.sequences),
        ("--registration", config.registration),
    ):
        if value is not None:
            parts.append(f"{flag} {value}")
    parts.append(f"--out {path}")
    return " ".join(parts)


def _folders(config: EvaluateConfig) -> list[_Folder]:
    """Every trained folder of the matrix; all missing ones named at once, each with the command that trains it."""
    root = config.checkpoints_dir
    if (root / MODEL_JSON).is_file():
        raise EvaluateError(
            f"{root} is itself a trained folder (it holds {MODEL_JSON}); --checkpoints names the folder that holds "
            "one folder per experiment and seed: <checkpoints>/<experiment>/seed<k>/model.json, e.g. "
            f"{root.parent / 'checkpoints'}/{config.experiments[0]}/{seed_folder(config.seeds[0])}/. Move it there "
            f"(or train with --out <checkpoints>/<experiment>/seed<k>) and pass that --checkpoints. Nothing was "
            "written."
        )
    wanted = config.folders()
    missing = [(n, s) for n, s in wanted if not (root / n / seed_folder(s)).is_dir()]
    if missing:
        commands = [_train_command(config, n, s, root / n / seed_folder(s)) for n, s in missing]
        shown = "\n  ".join(commands[:12]) + (f"\n  ... and {len(commands) - 12} more" if len(commands) > 12 else "")
        names = ", ".join(f"{root / n / seed_folder(s)}" for n, s in missing[:6])
        raise EvaluateError(
            f"no trained folder for {len(missing)} of the {len(wanted)} trainings evaluate lists ({names}"
            f"{' ...' if len(missing) > 6 else ''}): the experiments and seeds of params evaluate / train.seeds "
            f"(folders <checkpoints>/<experiment>/seed<k>) were not all trained. Train them with `dvc repro`, or:\n  "
            f"{shown}\nor remove them from evaluate.experiments / the seeds."
        )
    return [_folder(config, n, s) for n, s in wanted]


def _folder(config: EvaluateConfig, name: str, seed: int) -> _Folder:
    path = config.checkpoints_dir / name / seed_folder(seed)
    meta = read_meta(path)
    if int(meta.get("seed", seed)) != seed:
        raise EvaluateError(
            f"{path} holds the training of seed {meta.get('seed')}, not {seed}: the folder was moved "
            f"or copied. Re-train it with --seed {seed}."
        )
    return _Folder(name, seed, path, meta)


def _check_folder(folder: _Folder, config: EvaluateConfig, raw: RawStore) -> None:
    meta = folder.meta
    if meta["preset"] != config.preset:
        raise EvaluateError(
            f"{folder.path} was trained for the {meta['preset']!r} preset, but this evaluation is for "
            f"{config.preset!r}: "
            "its fusion levels and metric belong to the other data set. Point --checkpoints at this preset's folders."
        )
    check_classes(folder.path, meta, [r.attrs.class_names for r in raw.recordings()], raw.path)


def _check_stores(folders: list[_Folder], raw: RawStore, sequences: SequencesStore) -> None:
    """Every model was trained on these very stores: its eval recordings were then held out of its training."""
    bad = [why for f in folders if (why := trained_elsewhere(f.path, f.meta, raw, sequences)) is not None]
    if bad:
        raise EvaluateError(
            f"refusing to evaluate {len(bad)} model(s) trained on other stores than {sequences.path} and {raw.path}: "
            + "; ".join(bad[:6])
            + (f"; and {len(bad) - 6} more" if len(bad) > 6 else "")
            + ". Their training and validation recordings need not be the ones held out here, so the eval split may "
            "hold their training data and the models' scores would not be comparable. Re-train them on these stores "
            "(`dvc repro`, or `croptrail train --sequences "
            f"{sequences.path} --raw {raw.path}`), or evaluate with the stores they were trained on. Nothing was "
            "written."
        )


def _check_split(folders: list[_Folder], config: EvaluateConfig) -> None:
    seen = sorted(
        {
            f.name
            for f in folders
            if config.split
            in {
                (f.meta.get("config") or {}).get("train_split", "train"),
                (f.meta.get("config") or {}).get("val_split", "val"),
            }
        }
    )
    if seen and not config.in_sample:
        raise EvaluateError(
            f"split {config.split!r} is one the models were trained or validated on ({', '.join(seen[:4])}"
            f"{' ...' if len(seen) > 4 else ''}): its scores would be in-sample, not held out. Evaluate on the "
            "held-out "
            "split (--split eval), or pass --in-sample (params evaluate.in_sample: true) to evaluate on it anyway; the "
            "tables' titles then say so."
        )


def _split_count(sequences: SequencesStore, spacing: str, split: str) -> int:
    """How many samples of ``spacing`` end in a labelled frame of ``split``."""
    return int((read(sequences.spacing(spacing).split) == sequences.split_index(split)).sum())


def _check_labelled(sequences: SequencesStore, spacing: str, split: str) -> None:
    count = _split_count(sequences, spacing, split)
    if count == 0:
        raise EvaluateError(
            f"split {split!r} of {sequences.path} holds no labelled frame for spacing {spacing!r} (no sample ends in "
            "it): "
            "there is nothing to evaluate. Give the split recordings with labels (params sequences.splits, e.g. "
            "counts: "
            "{train: rest, val: 1, eval: 4}; params simulate.recordings for more data) and re-run `croptrail "
            "sequences` "
            "and the stages after it."
        )


def _dataset(
    cache: dict[tuple[Any, ...], Dataset[dict[str, Any]]], config: EvaluateConfig, folder: _Folder, spacing: str
) -> Dataset[dict[str, Any]]:
    meta = folder.meta
    registered = bool(meta["uses_registration"])
    size = tuple(int(v) for v in meta["size"])
    key = (
        spacing,
        registered,
        meta["odometry"] if registered else None,
        size,
        rgb_resize_of(meta),
        is_still(folder.model),
    )
    if key not in cache:
        source = SequenceSource(
            config.raw_path,
            config.sequences_path,
            config.registration_path if registered else None,
            spacing,
            config.split,
            meta["odometry"] or "refined",
        )
        dataset = network_dataset(source, folder.model, size, rgb_resize_of(meta))
        cache[key] = CachedDataset(dataset) if config.cache else dataset
    return cache[key]


def _panel_positions(config: EvaluateConfig, sequences: SequencesStore, spacing: str) -> list[int]:
    if config.panels == 0 or spacing not in sequences:
        return []
    count = _split_count(sequences, spacing, config.split)
    if count == 0:
        return []
    return sorted({int(round(v)) for v in np.linspace(0, count - 1, min(config.panels, count))})


def _evaluate(
    folder: _Folder,
    spacing: str,
    dataset: Dataset[dict[str, Any]],
    targets: list[tuple[str, int]],
    config: EvaluateConfig,
    device: torch.device,
    keep: list[int],
    panel_inputs: dict[int, tuple[np.ndarray, np.ndarray, str]],
    progress: Progress,
) -> tuple[Evaluation, list[np.ndarray]]:
    network, meta = load_trained(folder.path, device)
    k = len(meta["classes"])
    matrices: list[np.ndarray] = []
    kept: dict[int, np.ndarray] = {}
    task = progress.task(
        f"evaluate {folder.name} seed {folder.seed} on {spacing}", total=batches(dataset, config.batch_size)
    )
    position = 0
    try:
        for preds, batch in predictions(network, meta["model"], dataset, config.batch_size, device, config.num_workers):
            labels = batch["label"]
            for b in range(len(labels)):
                matrices.append(confusion_matrix(preds[b], labels[b], k).numpy())
                if position in keep:
                    kept[position] = preds[b].numpy().astype(np.uint8)
                    if position not in panel_inputs:
                        rgb = batch["frames"][b, -1].permute(1, 2, 0).numpy()
                        panel_inputs[position] = (
                            rgb,
                            labels[b].numpy(),
                            f"{batch['recording'][b]} #{int(batch['sample'][b])}",
                        )
                position += 1
            task.advance()
    finally:
        task.close()
    if position != len(targets):
        raise EvaluateError(
            f"{folder.path} on {spacing}: {position} predictions for {len(targets)} samples; the "
            "sequences store changed during the evaluation. Re-run it."
        )
    matrix_stack = np.stack(matrices).astype(np.int64) if matrices else np.zeros((0, k, k), np.int64)
    odometry = meta["odometry"] if is_registered(folder.model) else None
    ev = Evaluation.of_trained(folder.name, meta, spacing, matrix_stack, list(targets), folder.seed, odometry)
    return ev, [kept[p] for p in keep]


def _curves(folders: list[_Folder], metric: str) -> dict[str, list[TrainingCurve]]:
    """Each experiment's training curves per seed, from its dvclive TSVs and model.json's convergence verdict."""
    out: dict[str, list[TrainingCurve]] = {}
    for folder in folders:
        series = read_series(folder.path / DVCLIVE)
        verdict = folder.meta.get("convergence")
        out.setdefault(folder.name, []).append(
            TrainingCurve(
                seed=folder.seed,
                loss=series.get("train/loss", ([], [])),
                metric=series.get(f"val/{metric}", ([], [])),
                converged=bool(verdict["converged"]) if isinstance(verdict, dict) else None,
            )
        )
    return out


def _write(
    config: EvaluateConfig,
    tables: Tables,
    evaluations: dict[str, Evaluation],
    units: dict[str, Unit],
    panels: list[int],
    panel_inputs: dict[int, tuple[np.ndarray, np.ndarray, str]],
    panel_preds: dict[str, list[np.ndarray]],
    notes: list[str],
    curves: dict[str, list[TrainingCurve]],
) -> None:
    metric = tables.metric
    found = claims.effects(tables, config.claim_margin)
    provenance = compare_profile(config.profile, config.params_file)
    hint = f"`croptrail train --preset {config.preset} --experiment NAME --seed K` per seed, or `dvc repro`"
    with atomic_directory(config.out_dir) as tmp:
        metrics = tables.metrics_json()
        metrics["claims"] = {f"{e.claim}: {e.what}": e.verdict for e in found}
        (tmp / REPORT).write_text(markdown(tables, units, notes))
        (tmp / CLAIMS).write_text(claims.markdown(tables, found, provenance, hint))
        claims_json = claims.to_json(tables, found, provenance)
        (tmp / CLAIMS_JSON).write_text(json.dumps(claims_json, indent=2, allow_nan=False) + "\n")
        arrays = {f"m{k}": ev.sample_matrices for k, ev in enumerate(evaluations.values())}
        image_list = tables.bootstrap.images
        payload: dict[str, Any] = {
            "images_recording": np.array([r for r, _ in image_list], dtype=str),
            "images_frame": np.array([f for _, f in image_list], dtype=np.int64),
            **arrays,
            **{
                f"i{k}": np.array([tables.bootstrap.index[im] for im in ev.images], dtype=np.int64)
                for k, ev in enumerate(evaluations.values())
            },
        }
        np.savez_compressed(tmp / PER_IMAGE, **payload)
        results = {
            "preset": config.preset,
            "metric": metric,
            "split": config.split,
            "in_sample": config.in_sample,
            "seeds": config.seeds,
            "tables": metrics,
            "evaluations": {key: ev.to_json(metric) for key, ev in evaluations.items()},
            "per_image_counts": {
                "file": PER_IMAGE,
                "about": "per evaluation: m<k> [samples, K, K] confusion matrices M[gt, pred] of each eval sample, "
                "i<k> "
                "[samples] the index of its image in images_recording/images_frame (the bootstrap's unit)",
                "arrays": {key: {"matrices": f"m{k}", "images": f"i{k}"} for k, key in enumerate(evaluations)},
            },
            "bootstrap": {
                "resamples": config.bootstrap,
                "seed": config.bootstrap_seed,
                "confidence": config.confidence,
                "images": len(image_list),
                "unit": "seeds x blocks of labelled eval frames (crossed; blocks: "
                + ("whole recordings" if config.block_frames is None else f"{config.block_frames} frames")
                + ")",
                "blocks": tables.bootstrap.blocks,
            },
            "notes": notes,
            "panels": panels,
            "config": config.model_dump(mode="json"),
            "software": software_version(),
        }
        (tmp / RESULTS).write_text(json.dumps(results, indent=2, allow_nan=False) + "\n")
        table1_bars(tmp / BARS, tables)
        learning_curves(tmp / LEARNING_CURVES, config.preset, metric, curves)
        first = {m: next(ev for ev in u.evaluations if ev.seed == u.seeds[0]) for m, u in tables.table1.items()}
        columns = [
            (m, panel_preds[u.key], [first[m].per_image(metric)[p] for p in panels])
            for m, u in tables.table1.items()
            if u.key in panel_preds
        ]
        if panels and columns:
            base = first.get("unet")
            qualitative(
                tmp / QUALITATIVE,
                [panel_inputs[p][0] for p in panels],
                [panel_inputs[p][1] for p in panels],
                [panel_inputs[p][2] for p in panels],
                columns,
                None if base is None else [base.per_image(metric)[p] for p in panels],
                next(iter(evaluations.values())).classes,
                metric,
            )
    path = config.metrics_path
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(metrics, indent=2, allow_nan=False) + "\n")
