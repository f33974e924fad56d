"""The evaluate stage: trained folders -> eval-split confusion matrices -> Tables I-III (md + JSON), PNGs, DVC metrics.

Every listed folder is tested on the spacing it was trained on; the Table II folders (trained on regular spacing)
also on the Table I spacing (random). Metrics come from the data-set-level confusion matrix of each
evaluation (``models.metrics``); per-image scores (for the qualitative panels) from each sample's own matrix.
The report folder is written beside its destination and renamed into place, so a failed run leaves the
previous report intact.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from concurrent.futures import Executor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from data_schema.dataset import SequenceDataset, SequenceSource
from data_schema.provenance import require_same_extract_run, sequences_fingerprint
from data_schema.store import open_store, replace_directory, software_version
from models.metrics import confusion_matrix, iou_per_class, weighted_iou
from stages.evaluate.config import EvaluateConfig
from stages.evaluate.errors import EvaluateError
from stages.evaluate.figures import qualitative, table1_bars
from stages.evaluate.tables import METRIC, TABLE1_MODELS, Evaluation, Tables, markdown, select
from stages.runtime import NullProgress, Progress
from stages.train.artifacts import load_trained, read_meta
from stages.train.data import CachedDataset, ToNetworkSize
from stages.train.errors import TrainError
from stages.train.experiments import forward, is_registered, is_still

REPORT = "tables.md"
RESULTS = "results.json"
QUALITATIVE = "qualitative.png"
BARS = "table1.png"


@dataclass
class EvaluateSummary:
    out: str
    metrics: str
    metric: str
    evaluations: dict[str, Evaluation]
    tables: Tables
    seconds: float
    warnings: list[str] = field(default_factory=list)


@dataclass
class _Folder:
    name: str
    path: Path
    meta: dict[str, Any]

    @property
    def model(self) -> str:
        return str(self.meta["model"])


def run(config: EvaluateConfig, executor: Executor | None = None, progress: Progress | None = None) -> EvaluateSummary:
    """Evaluate every folder of ``config.experiments``; ``executor`` is unused (torch runs in this process)."""
    progress = progress or NullProgress()
    started = time.perf_counter()
    notes: list[str] = []
    metric = METRIC[config.preset]
    if config.threads:
        torch.set_num_threads(config.threads)
    device = _device(config.device)

    raw = open_store(config.raw_path, "raw")
    sequences = open_store(config.sequences_path, "sequences")
    folders = [_folder(config, name) for name in config.experiments]
    needs_registration = any(f.meta["uses_registration"] for f in folders)
    stores = [sequences]
    if needs_registration:
        stores.append(open_store(config.registration_path, "registration"))
    require_same_extract_run(raw, *stores)
    splits = [str(s) for s in sequences.root.attrs["splits"]]
    if config.split not in splits:
        raise EvaluateError(f"{sequences.path} has no split {config.split!r}; its splits are {', '.join(splits)}.")
    fingerprint = sequences_fingerprint(sequences)
    for f in folders:
        _check_folder(f, config, raw, sequences.path, fingerprint, notes)

    units = [(f, str(f.meta["spacing"])) for f in folders]
    units += [(f, config.spacing) for f in folders
              if f.meta["spacing"] == config.regular and not is_still(f.model) and config.regular != config.spacing]
    for spacing in sorted({s for _, s in units}):
        if spacing not in sequences.groups:
            raise EvaluateError(
                f"{sequences.path} has no spacing mode {spacing!r} (it has {', '.join(sorted(sequences.groups))}); "
                "the evaluation needs it to test the models listed."
            )

    datasets: dict[tuple[Any, ...], Dataset[dict[str, Any]]] = {}
    panel_spacing = config.spacing
    panels = _panel_positions(config, sequences, panel_spacing)
    panel_preds: dict[str, list[np.ndarray]] = {}
    panel_inputs: dict[int, tuple[np.ndarray, np.ndarray, str]] = {}
    evaluations: dict[str, Evaluation] = {}
    for folder, spacing in units:
        dataset = _dataset(datasets, config, folder, spacing)
        if len(dataset) == 0:  # type: ignore[arg-type]
            raise EvaluateError(f"{sequences.path}/{spacing} has no samples in split {config.split!r}: nothing to evaluate.")
        keep = panels if spacing == panel_spacing and folder.model in TABLE1_MODELS else []
        ev, preds = _evaluate(folder, spacing, dataset, config, device, keep, panel_inputs, progress)
        evaluations[ev.key] = ev
        if keep:
            panel_preds[ev.key] = preds

    tables = Tables(metric, config.preset, *select(evaluations, config.spacing, config.regular, config.odometry,
                                                    config.ablation_odometry),
                    config.spacing, config.regular, config.odometry, config.ablation_odometry)
    for label, table, wanted in (("Table I", tables.table1, TABLE1_MODELS),):
        missing = [m for m in wanted if m not in table]
        if missing:
            notes.append(f"{label} lacks {', '.join(missing)}: no listed folder is such a model trained on "
                         f"{config.spacing} spacing (ST models with {config.odometry} odometry)")
    _write(config, tables, evaluations, panels, panel_inputs, panel_preds, notes)
    return EvaluateSummary(out=str(config.out_dir), metrics=str(config.metrics_path), metric=metric,
                           evaluations=evaluations, tables=tables, seconds=time.perf_counter() - started, warnings=notes)


def _device(choice: str) -> torch.device:
    if choice == "cuda" and not torch.cuda.is_available():
        raise EvaluateError("device 'cuda' was asked for, but torch sees no CUDA GPU here. Use --device cpu (or auto).")
    return torch.device("cuda" if choice == "cuda" or (choice == "auto" and torch.cuda.is_available()) else "cpu")


def _folder(config: EvaluateConfig, name: str) -> _Folder:
    path = config.checkpoints_dir / name
    if not path.is_dir():
        raise EvaluateError(
            f"no trained folder {path}: evaluate lists {name!r} in its experiments, but it was not trained. "
            f"Train it (`croptrail train --preset {config.preset} --experiment {name} --out {path}` or `dvc repro`), "
            "or remove it from params evaluate.experiments."
        )
    try:
        meta = read_meta(path)
    except TrainError as exc:
        raise EvaluateError(str(exc)) from None
    return _Folder(name, path, meta)


def _check_folder(folder: _Folder, config: EvaluateConfig, raw: Any, sequences: str, fingerprint: str,
                  notes: list[str]) -> None:
    meta = folder.meta
    if meta["preset"] != config.preset:
        raise EvaluateError(
            f"{folder.path} was trained for the {meta['preset']!r} preset, but this evaluation is for {config.preset!r}: "
            "its fusion levels and metric belong to the other data set. Point --checkpoints at this preset's folders."
        )
    names = {tuple(g.attrs.get("class_names") or ()) for g in raw.groups.values()}
    if tuple(meta["classes"]) not in names:
        raise EvaluateError(
            f"{folder.path} predicts classes {meta['classes']}, but {raw.path} labels {sorted(names)}: it was trained on "
            "another data set."
        )
    trained_on = meta.get("provenance", {}).get("sequences_fingerprint")
    if trained_on is not None and trained_on != fingerprint:
        notes.append(f"{folder.name} was trained on other sequences than {sequences} (sequences fingerprint "
                     f"{trained_on} vs {fingerprint}): its eval split may overlap its training data")


def _dataset(cache: dict[tuple[Any, ...], Dataset[dict[str, Any]]], config: EvaluateConfig, folder: _Folder,
             spacing: str) -> Dataset[dict[str, Any]]:
    meta = folder.meta
    registered = bool(meta["uses_registration"])
    size = tuple(int(v) for v in meta["size"])
    key = (spacing, registered, meta["odometry"] if registered else None, size, is_still(folder.model))
    if key not in cache:
        source = SequenceSource(config.raw_path, config.sequences_path, config.registration_path if registered else None,
                                spacing, config.split, meta["odometry"] or "refined")
        dataset = SequenceDataset(source, size, last_only=is_still(folder.model), transform=ToNetworkSize(size))  # type: ignore[arg-type]
        cache[key] = CachedDataset(dataset) if config.cache else dataset
    return cache[key]


def _panel_positions(config: EvaluateConfig, sequences: Any, spacing: str) -> list[int]:
    if config.panels == 0 or spacing not in sequences.groups:
        return []
    splits = [str(s) for s in sequences.root.attrs["splits"]]
    count = int((sequences.group(spacing)["split"][:] == splits.index(config.split)).sum())
    if count == 0:
        return []
    return sorted({int(round(v)) for v in np.linspace(0, count - 1, min(config.panels, count))})


def _evaluate(folder: _Folder, spacing: str, dataset: Dataset[dict[str, Any]], config: EvaluateConfig,
              device: torch.device, keep: list[int], panel_inputs: dict[int, tuple[np.ndarray, np.ndarray, str]],
              progress: Progress) -> tuple[Evaluation, list[np.ndarray]]:
    try:
        network, meta = load_trained(folder.path, device)
    except TrainError as exc:
        raise EvaluateError(str(exc)) from None
    classes, weights = list(meta["classes"]), [float(w) for w in meta["class_weights"]]
    k = len(classes)
    metric = METRIC[config.preset]
    matrix = torch.zeros(k, k, dtype=torch.int64)
    per_image: list[float] = []
    kept: dict[int, np.ndarray] = {}
    loader = DataLoader(dataset, batch_size=config.batch_size, shuffle=False, num_workers=config.num_workers)
    task = progress.task(f"evaluate {folder.name} on {spacing}", total=len(loader))
    position = 0
    try:
        with torch.inference_mode():
            for batch in loader:
                frames = batch["frames"].to(device)
                shift = batch["shift"].to(device) if "shift" in batch else None
                depth = batch["target_depth"].to(device) if "target_depth" in batch else None
                preds = forward(network, meta["model"], frames, shift, depth).argmax(1).cpu()
                labels = batch["label"]
                for b in range(len(labels)):
                    m = confusion_matrix(preds[b], labels[b], k)
                    matrix += m
                    per_image.append(_score(m, weights, metric))
                    if position in keep:
                        kept[position] = preds[b].numpy().astype(np.uint8)
                        if position not in panel_inputs:
                            rgb = batch["frames"][b, -1].permute(1, 2, 0).numpy()
                            panel_inputs[position] = (rgb, labels[b].numpy(), f"{batch['recording'][b]} #{int(batch['sample'][b])}")
                    position += 1
                task.advance()
    finally:
        task.close()
    ev = Evaluation(
        name=folder.name, model=folder.model, train_spacing=str(meta["spacing"]), test_spacing=spacing,
        odometry=meta["odometry"] if is_registered(folder.model) else None, classes=classes, weights=weights,
        matrix=matrix.numpy(), per_image=per_image, samples=position, best_epoch=int(meta["best"]["epoch"]),
    )
    return ev, [kept[p] for p in keep]


def _score(matrix: torch.Tensor, weights: list[float], metric: str) -> float:
    if metric == "wiou":
        return float(weighted_iou(matrix, torch.tensor(weights, dtype=torch.float64)))
    return float(torch.nanmean(iou_per_class(matrix)))


def _write(config: EvaluateConfig, tables: Tables, evaluations: dict[str, Evaluation], panels: list[int],
           panel_inputs: dict[int, tuple[np.ndarray, np.ndarray, str]], panel_preds: dict[str, list[np.ndarray]],
           notes: list[str]) -> None:
    out = config.out_dir
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    try:
        metrics = tables.metrics_json()
        (tmp / REPORT).write_text(markdown(tables, evaluations, notes))
        results = {
            "preset": config.preset, "metric": tables.metric, "split": config.split, "tables": metrics,
            "evaluations": {key: ev.to_json() for key, ev in evaluations.items()}, "notes": notes,
            "panels": panels, "config": config.model_dump(mode="json"), "software": software_version(),
        }
        (tmp / RESULTS).write_text(json.dumps(results, indent=2, allow_nan=False) + "\n")
        table1_bars(tmp / BARS, tables)
        columns = [(m, panel_preds[ev.key], [ev.per_image[p] for p in panels]) for m, ev in tables.table1.items()
                   if ev.key in panel_preds]
        if panels and columns:
            base = tables.table1.get("unet")
            qualitative(tmp / QUALITATIVE, [panel_inputs[p][0] for p in panels], [panel_inputs[p][1] for p in panels],
                        [panel_inputs[p][2] for p in panels], columns,
                        None if base is None else [base.per_image[p] for p in panels],
                        next(iter(evaluations.values())).classes, tables.metric)
        replace_directory(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    path = config.metrics_path
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = path.with_name(f".{path.name}.tmp")
    staging.write_text(json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    os.replace(staging, path)
