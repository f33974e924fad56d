"""The nuisance study's scoring: every arm's models on every test data set, on all labelled pixels and on the pixels
the nuisance changed (the raw store's ``affected`` flags, the simulator's ground truth), with two-level intervals.

All data sets of one preset are simulated from the same seed, so their eval recordings are the same scenes, frames
and sensor noise: only the nuisance differs. That makes every comparison paired, across models, arms and data sets,
by seed and by eval recording (one :class:`SeedBlockBootstrap` over the shared eval images). The pairing is checked,
not assumed: data sets whose eval images differ are refused, and so is a trained folder whose recorded training
stores are not the data set its arm declares, or whose training recordings overlap the eval recordings it is tested
on.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from data_schema.dataset import SequenceDataset, SequenceSource, resize_nearest
from data_schema.errors import StoreError
from data_schema.provenance import require_same_extract_run
from data_schema.raw import AFFECTED_BITS, RawStore
from data_schema.registration import RegistrationStore
from data_schema.sequences import SequencesStore
from data_schema.spec import UNLABELED
from data_schema.store import read
from models.metrics import confusion_matrix
from models.trained import (
    MODEL_JSON,
    check_classes,
    is_registered,
    is_still,
    load_trained,
    network_dataset,
    read_meta,
    rgb_resize_of,
)
from models.trained.experiments import parse_experiment
from models.trained.inference import predictions
from models.trained.provenance import trained_elsewhere
from models.trained.scoring import METRIC, Estimate, Evaluation, SeedBlockBootstrap, Unit
from stages.nuisances.config import CLEAN, STUDY_NUISANCES, NuisancesConfig
from stages.nuisances.errors import NuisancesError
from stages.runtime import StageContext, check_store_preset

#: Pixel sets a model is scored on: every labelled pixel, those the test set's nuisance changed, the rest.
REGIONS = ("all", "affected", "unaffected")


@dataclass(frozen=True)
class Arm:
    """Trained on data set ``train``, tested on data set ``test``."""

    train: str
    test: str

    @property
    def name(self) -> str:
        return f"{self.train}→{self.test}"


@dataclass
class Stores:
    variant: str
    raw: RawStore
    sequences: SequencesStore
    registration: RegistrationStore | None
    paths: dict[str, str]


@dataclass
class NuisanceResult:
    """One nuisance's arms: scores per (arm, experiment, region) and the differences that answer the questions."""

    variant: str
    affected_share: float  # of the labelled eval pixels
    frames_affected: float  # share of labelled eval frames with at least one affected labelled pixel
    earlier_affected: float  # share of eval samples with at least one affected earlier frame
    scores: dict[tuple[str, str, str], Estimate] = field(default_factory=dict)
    differences: list[tuple[str, str, str, Estimate]] = field(default_factory=list)  # (label, arm, region, est)


@dataclass
class NuisancesSummary:
    out: str
    metric: str
    preset: str
    experiments: list[str]
    seeds: list[int]
    images: int
    recordings: int
    undecidable: str
    clean: dict[tuple[str, str], Estimate]  # (experiment, "all") -> score on the clean arm
    clean_differences: list[tuple[str, Estimate]]
    results: list[NuisanceResult]
    seconds: float = 0.0
    warnings: list[str] = field(default_factory=list)


def run(config: NuisancesConfig, ctx: StageContext | None = None) -> NuisancesSummary:
    ctx = ctx or StageContext.inline()
    started = time.perf_counter()
    metric = METRIC[config.preset]
    device = torch.device(
        "cuda" if config.device == "cuda" or (config.device == "auto" and ctx.device == "cuda") else "cpu"
    )
    if config.threads:
        torch.set_num_threads(config.threads)
    stores = {v: _open(config, v) for v in [CLEAN, *config.variants]}
    images = _common_eval_images(config, stores)
    arms = [Arm(CLEAN, CLEAN)] + [a for v in config.variants for a in (Arm(CLEAN, v), Arm(v, v))]
    folders = _folders(config, arms, stores)

    evaluations: dict[str, list[Evaluation]] = {}
    masks: dict[tuple[str, tuple[int, int]], list[np.ndarray]] = {}
    task = ctx.progress.task("nuisance study", total=len(folders))
    try:
        for (arm, experiment, seed), (path, meta) in folders.items():
            network, meta = load_trained(path, device)
            dataset = _dataset(stores[arm.test], meta, config.split)
            size = (int(meta["size"][0]), int(meta["size"][1]))
            if (arm.test, size) not in masks:
                masks[(arm.test, size)] = _affected_masks(stores[arm.test], dataset, size)
            per_region = _confusions(network, meta, dataset, masks[(arm.test, size)], config, device)
            targets = _targets(dataset)
            for region, matrices in per_region.items():
                key = _key(arm, experiment, region)
                evaluations.setdefault(key, []).append(
                    Evaluation.of_trained(
                        key, meta, str(meta["spacing"]), matrices, targets, seed, meta.get("odometry")
                    )
                )
            task.advance()
    finally:
        task.close()

    bootstrap = SeedBlockBootstrap(
        images, config.bootstrap, config.bootstrap_seed, config.confidence, metric, config.block_frames
    )
    units = {key: Unit(evs) for key, evs in evaluations.items()}
    notes: list[str] = []
    undecidable = bootstrap.undecidable_reason(len(config.seeds))
    if undecidable:
        notes.append(f"nothing can be decided from this study: {undecidable}. Nothing is marked")
    pairs = _pairs(config.experiments)
    clean_arm = Arm(CLEAN, CLEAN)
    clean = {(e, "all"): bootstrap.estimate(units[_key(clean_arm, e, "all")]) for e in config.experiments}
    clean_differences = [
        (f"{a} − {b}", bootstrap.difference(units[_key(clean_arm, a, "all")], units[_key(clean_arm, b, "all")]))
        for a, b in pairs
    ]
    results = []
    for variant in config.variants:
        result = NuisanceResult(variant, *_exposure(stores[variant], images, config.split))
        here = [Arm(CLEAN, variant), Arm(variant, variant)]
        for arm in here:
            for e in config.experiments:
                for region in REGIONS:
                    result.scores[(arm.name, e, region)] = bootstrap.estimate(units[_key(arm, e, region)])
            for a, b in pairs:
                for region in ("all", "affected"):
                    result.differences.append(
                        (
                            f"{a} − {b}",
                            arm.name,
                            region,
                            bootstrap.difference(units[_key(arm, a, region)], units[_key(arm, b, region)]),
                        )
                    )
        for e in config.experiments:
            for region in ("all", "affected"):
                result.differences.append(
                    (
                        f"{e}: trained on {variant} − trained clean",
                        f"→{variant}",
                        region,
                        bootstrap.difference(units[_key(here[1], e, region)], units[_key(here[0], e, region)]),
                    )
                )
            result.differences.append(
                (
                    f"{e}: tested on {variant} − tested clean (trained clean)",
                    f"clean→{variant} vs clean→clean",
                    "all",
                    bootstrap.difference(units[_key(here[0], e, "all")], units[_key(clean_arm, e, "all")]),
                )
            )
        if result.affected_share == 0:
            notes.append(
                f"{variant}: no labelled eval pixel is affected"
                + (" (robot pixels are unlabelled: extract sets them to ignore)" if variant == "robot" else "")
                + "; its 'affected' scores are undefined"
            )
        results.append(result)
    summary = NuisancesSummary(
        out=str(config.out_dir),
        metric=metric,
        preset=config.preset,
        experiments=list(config.experiments),
        seeds=list(config.seeds),
        images=len(images),
        recordings=len({r for r, _ in images}),
        undecidable=undecidable,
        clean=clean,
        clean_differences=clean_differences,
        results=results,
        warnings=notes,
    )
    from stages.nuisances.report import write_report  # matplotlib only when writing

    summary.seconds = time.perf_counter() - started

    write_report(config, summary, {v: s.paths for v, s in stores.items()})
    summary.seconds = time.perf_counter() - started
    return summary


def _key(arm: Arm, experiment: str, region: str) -> str:
    return f"{experiment}|{arm.name}|{region}"


def _pairs(experiments: list[str]) -> list[tuple[str, str]]:
    """ST − T, T − still and ST − still among the experiments (each family's first of each kind)."""
    st = [e for e in experiments if is_registered(parse_experiment(e).model)]
    still = [e for e in experiments if is_still(parse_experiment(e).model)]
    temporal = [e for e in experiments if e not in st and e not in still]
    pairs = []
    for s in st:
        family = parse_experiment(s).model.removeprefix("st-")
        t = next((e for e in temporal if parse_experiment(e).model == f"t-{family}"), None)
        if t:
            pairs.append((s, t))
    for t in temporal:
        pairs += [(t, u) for u in still[:1]]
    for s in st:
        pairs += [(s, u) for u in still[:1]]
    return pairs


def _open(config: NuisancesConfig, variant: str) -> Stores:
    folder = config.dataset(variant)
    paths = {kind: str(folder / f"{kind}.zarr") for kind in ("raw", "sequences", "registration")}
    missing = [p for p in paths.values() if not Path(p).exists()]
    if missing:
        raise NuisancesError(
            f"the {variant} data set of the {config.preset} study is incomplete: {', '.join(missing)} missing. Build "
            "it with the study's pipeline (`dvc repro studies/nuisances/dvc.yaml`, or `croptrail simulate --variant "
            f"{variant}` then extract, refine, sequences and register into {folder})."
        )
    try:
        raw = RawStore.open(paths["raw"])
        sequences = SequencesStore.open(paths["sequences"])
        registration = RegistrationStore.open(paths["registration"])
        require_same_extract_run(raw.store, sequences.store, registration.store)
    except StoreError as exc:
        raise NuisancesError(str(exc)) from None
    check_store_preset(config.preset, raw, "the nuisance study")
    if variant != CLEAN and not any(r.affected is not None for r in raw.recordings()):
        raise NuisancesError(
            f"{paths['raw']} has no per-pixel 'affected' flags, so the pixels under the {variant} nuisance are "
            f"unknown: simulate it with `croptrail simulate --variant {variant}` (the simulator publishes "
            "/ground_truth/affected whenever a nuisance is on) and extract it again."
        )
    return Stores(variant, raw, sequences, registration, paths)


def _split_recordings(stores: Stores, spacing: str, split: str) -> set[str]:
    group = stores.sequences.spacing(spacing)
    if split not in stores.sequences.splits:
        return set()
    index = np.flatnonzero(read(group.split) == stores.sequences.split_index(split))
    names, recs = stores.sequences.recordings, read(group.recording)
    return {names[int(recs[i])] for i in index}


def _eval_images(stores: Stores, spacing: str, split: str) -> list[tuple[str, int]]:
    if split not in stores.sequences.splits:
        raise NuisancesError(
            f"{stores.paths['sequences']} has no split {split!r}; it has {', '.join(stores.sequences.splits)}."
        )
    return sorted(set(stores.sequences.targets(spacing, split)))


def _common_eval_images(config: NuisancesConfig, stores: dict[str, Stores]) -> list[tuple[str, int]]:
    """The eval images every data set shares; refused unless they are the same (the arms are then paired)."""
    spacings = sorted({parse_experiment(e).spacing for e in config.experiments})
    reference = {s: _eval_images(stores[CLEAN], s, config.split) for s in spacings}
    for variant, st in stores.items():
        for s in spacings:
            if _eval_images(st, s, config.split) != reference[s]:
                raise NuisancesError(
                    f"the {config.split} images of {st.paths['sequences']} are not those of "
                    f"{stores[CLEAN].paths['sequences']} ({s} spacing): the study compares the same frames with and "
                    f"without the {variant} nuisance, so every data set must be simulated with the same seed, "
                    "recordings and duration, and split the same way (sequences.seed, sequences.splits). Rebuild "
                    "them from one params file."
                )
    return sorted({im for images in reference.values() for im in images})


def _folders(
    config: NuisancesConfig, arms: list[Arm], stores: dict[str, Stores]
) -> dict[tuple[Arm, str, int], tuple[Path, dict[str, Any]]]:
    wanted = [(arm, e, s) for arm in arms for e in config.experiments for s in config.seeds]
    trained = {(arm.train, e, s) for arm, e, s in wanted}
    missing = [
        config.folder(v, e, s) for v, e, s in sorted(trained) if not (config.folder(v, e, s) / MODEL_JSON).is_file()
    ]
    if missing:
        raise NuisancesError(
            f"no trained folder at {', '.join(str(p) for p in missing[:6])}{' ...' if len(missing) > 6 else ''} "
            f"({len(missing)} of {len(trained)}): every arm reads <checkpoints>/<preset>-<variant>/<experiment>/"
            "seed<k>/. Train them with the study's pipeline (`dvc repro studies/nuisances/dvc.yaml`), or drop them "
            "from nuisances.experiments / seeds / variants."
        )
    bad: list[str] = []
    metas: dict[tuple[str, str, int], dict[str, Any]] = {}
    for variant, experiment, seed in sorted(trained):
        path = config.folder(variant, experiment, seed)
        meta = read_meta(path)
        declared = stores[variant]
        if meta["preset"] != config.preset:
            bad.append(f"{path} (trained for the {meta['preset']!r} preset, this study is {config.preset!r})")
        elif (why := trained_elsewhere(path, meta, declared.raw, declared.sequences)) is not None:
            bad.append(
                f"{why}: its arm declares it trained on {declared.paths['raw']} and {declared.paths['sequences']}"
            )
        elif (recorded := _recorded_data_set(meta)) is not None and recorded != config.dataset(variant).name:
            bad.append(
                f"{path} (its model.json records training on the {recorded} data set, {_recorded_path(meta)}; its arm "
                f"declares {declared.paths['raw']})"
            )
        check_classes(path, meta, [r.attrs.class_names for r in declared.raw.recordings()], declared.paths["raw"])
        metas[(variant, experiment, seed)] = meta
    for arm in arms:
        for spacing in sorted({parse_experiment(e).spacing for e in config.experiments}):
            seen = _split_recordings(stores[arm.train], spacing, "train") | _split_recordings(
                stores[arm.train], spacing, "val"
            )
            leaked = sorted(seen & _split_recordings(stores[arm.test], spacing, config.split))
            if leaked:
                bad.append(
                    f"arm {arm.name}: recording(s) {', '.join(leaked)} are training data in "
                    f"{stores[arm.train].paths['sequences']} and {config.split} data in "
                    f"{stores[arm.test].paths['sequences']}"
                )
    if bad:
        raise NuisancesError(
            f"refusing to score {len(bad)} arm(s): " + "; ".join(bad[:6]) + ". A model is tested only where its "
            "recorded training stores are the data set its arm names and its eval recordings were held out of its "
            "training. Re-train it with the study's pipeline (`dvc repro studies/nuisances/dvc.yaml`). Nothing was "
            "written."
        )
    return {(arm, e, s): (config.folder(arm.train, e, s), metas[(arm.train, e, s)]) for arm, e, s in wanted}


def _recorded_path(meta: dict[str, Any]) -> str | None:
    raw = ((meta.get("provenance") or {}).get("inputs") or {}).get("raw") or {}
    return str(raw["path"]) if raw.get("path") else None


def _recorded_data_set(meta: dict[str, Any]) -> str | None:
    """The study data set (``<preset>-<variant>`` folder) a trained folder's raw store sat in, when it was one.

    The study's data sets share their frame lists (same seed, same frames: only the pixels differ), so the
    fingerprints that keep other recordings apart cannot tell them apart; the data set's folder name, which the
    study's pipeline gives every training, does."""
    recorded = _recorded_path(meta)
    if recorded is None:
        return None
    name = Path(recorded).parent.name
    preset, _, variant = name.partition("-")
    return name if preset in ("field", "glasshouse") and variant in (CLEAN, *STUDY_NUISANCES) else None


def _dataset(stores: Stores, meta: dict[str, Any], split: str) -> SequenceDataset:
    registered = is_registered(str(meta["model"]))
    source = SequenceSource(
        stores.paths["raw"],
        stores.paths["sequences"],
        stores.paths["registration"] if registered else None,
        str(meta["spacing"]),
        split,
        str(meta.get("odometry") or "refined"),
    )
    return network_dataset(source, str(meta["model"]), [int(v) for v in meta["size"]], rgb_resize_of(meta))


def _targets(dataset: SequenceDataset) -> list[tuple[str, int]]:
    return [(dataset.recordings[int(dataset.recording_of[s])], int(dataset.frames[s][-1])) for s in dataset.indices]


def _affected_masks(stores: Stores, dataset: SequenceDataset, size: tuple[int, int]) -> list[np.ndarray]:
    """Per eval sample, its labelled frame's pixels under the data set's nuisance, at the network size."""
    bit = AFFECTED_BITS.get(stores.variant, 0)
    out = []
    for name, frame in _targets(dataset):
        affected = stores.raw.recording(name).affected
        if affected is None or bit == 0:
            mask = np.zeros((size[1], size[0]), bool)
        else:
            mask = resize_nearest((read(affected, frame) & bit) > 0, size)
        out.append(mask)
    return out


def _confusions(
    network: torch.nn.Module,
    meta: dict[str, Any],
    dataset: SequenceDataset,
    masks: list[np.ndarray],
    config: NuisancesConfig,
    device: torch.device,
) -> dict[str, np.ndarray]:
    """Per region, ``[samples, K, K]`` confusion matrices (labels outside the region ignored)."""
    k = len(meta["classes"])
    out: dict[str, list[np.ndarray]] = {r: [] for r in REGIONS}
    i = 0
    for preds, batch in predictions(network, str(meta["model"]), dataset, config.batch_size, device):
        for b in range(len(preds)):
            label = batch["label"][b]
            mask = torch.from_numpy(masks[i])
            i += 1
            out["all"].append(confusion_matrix(preds[b], label, k).numpy())
            out["affected"].append(confusion_matrix(preds[b], torch.where(mask, label, UNLABELED), k).numpy())
            out["unaffected"].append(confusion_matrix(preds[b], torch.where(mask, UNLABELED, label), k).numpy())
    return {r: np.stack(m).astype(np.int64) for r, m in out.items()}


def _exposure(stores: Stores, images: list[tuple[str, int]], split: str) -> tuple[float, float, float]:
    """How much of the eval data the nuisance touches: share of labelled pixels, of labelled frames, and of samples
    with an affected earlier frame (at the recorded resolution)."""
    bit = AFFECTED_BITS[stores.variant]
    labelled = hit = frames_hit = 0
    for name, frame in images:
        rec = stores.raw.recording(name)
        label = read(rec.label, frame)
        flags = read(rec.affected, frame) if rec.affected is not None else np.zeros_like(label)
        ok = label != UNLABELED
        under = ok & ((flags & bit) > 0)
        labelled += int(ok.sum())
        hit += int(under.sum())
        frames_hit += int(under.any())
    earlier = []
    group = stores.sequences.spacing(
        "random" if "random" in stores.sequences.spacings else stores.sequences.spacings[0]
    )
    index = np.flatnonzero(read(group.split) == stores.sequences.split_index(split))
    names, frames, recs = stores.sequences.recordings, read(group.frames), read(group.recording)
    touched: dict[str, np.ndarray] = {}
    for i in index:
        name = names[int(recs[i])]
        if name not in touched:
            per_frame = stores.raw.recording(name).affected
            touched[name] = (
                np.zeros(0, bool)
                if per_frame is None
                else np.asarray(((read(per_frame) & bit) > 0).reshape(per_frame.shape[0], -1).any(1))
            )
        before = frames[i, :-1]
        earlier.append(bool(touched[name].size and touched[name][before].any()))
    return (
        hit / labelled if labelled else 0.0,
        frames_hit / len(images) if images else 0.0,
        float(np.mean(earlier)) if earlier else 0.0,
    )
