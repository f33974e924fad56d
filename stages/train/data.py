"""Training inputs: every check before the first batch, and the Lightning data module over ``SequenceDataset``.

:func:`check_inputs` opens the stores through the typed readers of ``data_schema`` (each validated once per
process) and fails early, with one clear paragraph, on anything that would otherwise break mid-training:
stores of another extract run, a registration computed for other samples or lacking the pose source
(``data_schema.registration.check_matches``), an empty split, labels outside the class list, no annotated
pixel. It also counts the training split's labels for the class weights (paper Eq. 9).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from data_schema.dataset import SequenceDataset, SequenceSource, label_counts
from data_schema.errors import StoreError
from data_schema.provenance import provenance_inputs, require_same_extract_run, sequences_fingerprint
from data_schema.raw import RawStore
from data_schema.registration import RegistrationStore, check_matches
from data_schema.sequences import SequencesStore
from data_schema.store import read
from models.losses import class_frequencies, class_weights
from models.trained import CachedDataset, network_dataset
from stages.runtime import check_store_preset
from stages.train.config import TrainConfig
from stages.train.errors import TrainError


@dataclass
class TrainingInputs:
    raw: str
    sequences: str
    registration: str | None
    class_names: list[str]
    #: annotated pixels per class in the training split, their share f_c and the loss weights w_c
    counts: list[int]
    frequencies: list[float]
    weights: list[float]
    samples: dict[str, int]
    provenance: dict[str, Any]
    warnings: list[str] = field(default_factory=list)

    @property
    def num_classes(self) -> int:
        return len(self.class_names)


def _weights(
    config: TrainConfig,
    raw: RawStore,
    recordings: list[str],
    class_names: list[str],
    frequencies: torch.Tensor,
    notes: list[str],
) -> list[float]:
    """The class weights of the loss and of wIoU: computed from the training labels, or the data set's own."""
    if config.class_weights == "data":
        return [float(w) for w in class_weights(frequencies)]
    found = {}
    for name in recordings:
        published = raw.recording(name).attrs.published or {}
        weights = published.get("weights")
        if not isinstance(weights, list) or len(weights) != len(class_names):
            raise TrainError(
                f"train.class_weights is 'published', but {raw.path}/{name} holds no published class weights for its "
                f"classes {class_names} (raw attr published.weights: {weights!r}; only a BUP20/SB20 import whose yaml "
                "has super_categories names and weights for every class has them). Use train.class_weights: data, "
                "or re-extract the published data set."
            )
        found[name] = [float(w) for w in weights]
    if len({tuple(w) for w in found.values()}) > 1:
        raise TrainError(
            f"train.class_weights is 'published', but the recordings of {raw.path} hold different published weights "
            f"({found}); use train.class_weights: data."
        )
    weights = next(iter(found.values()))
    notes.append(f"class weights: the data set's published ones {weights} (train.class_weights: published)")
    return weights


def class_names_of(raw: RawStore, recordings: list[str]) -> list[str]:
    """The one class list of the recordings used (raw.zarr group attrs ``class_names``)."""
    lists = {}
    for name in recordings:
        names = raw.recording(name).attrs.class_names
        if not names:
            raise TrainError(
                f"{raw.path}: recording {name!r} has no class_names attribute, so the classes of its labels are "
                "unknown. Re-run `croptrail extract` with class_names set (params extract.class_names)."
            )
        lists[name] = [str(n) for n in names]
    distinct = {tuple(v) for v in lists.values()}
    if len(distinct) > 1:
        disagree = "; ".join(f"{k}: {v}" for k, v in lists.items())
        raise TrainError(
            f"{raw.path}: the recordings disagree on the class list ({disagree}); "
            "one model needs one class list: extract them with the same class_names."
        )
    names = next(iter(lists.values()))
    if len(names) < 2:
        raise TrainError(f"{raw.path}: class list {names} has fewer than 2 classes; segmentation needs at least two.")
    return names


def check_inputs(config: TrainConfig) -> TrainingInputs:
    """Open each store once (validated once per process, ``data_schema.store.open_store``) and check everything a
    training needs before its first batch; a :class:`TrainError` (or the data contract's ``StoreError``) otherwise."""
    notes: list[str] = []
    raw = RawStore.open(config.raw_path)
    check_store_preset(config.preset, raw, f"training {config.exp.name}")
    sequences = SequencesStore.open(config.sequences_path)
    stores = {"raw": raw.store, "sequences": sequences.store}
    if config.spacing not in sequences:
        raise TrainError(
            f"{sequences.path} has no spacing mode {config.spacing!r}; it has {', '.join(sorted(sequences.spacings))}. "
            "Choose one of those (--spacing), or add the mode to params sequences.spacings and re-run "
            "`croptrail sequences`."
        )
    splits = sequences.splits
    for split in (config.train_split, config.val_split):
        if split not in splits:
            raise TrainError(f"{sequences.path} has no split {split!r}; its splits are {', '.join(splits)}.")
    registration_path = None
    if config.registered:
        registration_path = config.registration_path
        if registration_path is None:
            raise TrainError(
                f"{config.model} is a spatial-temporal model: it needs the cached registration (Δ) of its frame pairs. "
                "Pass --registration data/<preset>/registration.zarr (the output of `croptrail register`)."
            )
        registration = RegistrationStore.open(registration_path)
        check_matches(registration, sequences, config.odometry, config.spacing)  # a StoreError says what to re-run
        stores["registration"] = registration.store
    elif config.registration is not None:
        notes.append(f"{config.model} uses no registration: {config.registration} is not read")
    require_same_extract_run(raw.store, *[s for k, s in stores.items() if k != "raw"])

    group = sequences.spacing(config.spacing)
    split_of = read(group.split)
    samples = {
        split: int(np.count_nonzero(split_of == sequences.split_index(split)))
        for split in (config.train_split, config.val_split)
    }
    sources = {
        split: SequenceSource(raw.path, sequences.path, registration_path, config.spacing, split, config.odometry)
        for split in (config.train_split, config.val_split)
    }
    empty = [s for s, n in samples.items() if n == 0]
    if empty:
        raise TrainError(
            f"{sequences.path}/{config.spacing} has no samples in split(s) {', '.join(empty)} (samples per split: "
            f"{samples}); training needs both a training and a validation split. Give the splits more recordings "
            "(params sequences.splits) or record more data."
        )
    recordings = sequences.recordings
    used = sorted({recordings[int(r)] for r in np.unique(read(group.recording))})
    class_names = class_names_of(raw, used)
    try:
        counts = label_counts(sources[config.train_split], len(class_names))
        label_counts(sources[config.val_split], len(class_names))  # the same range check, before training starts
    except StoreError as exc:
        raise TrainError(str(exc)) from None
    if counts.sum() == 0:
        raise TrainError(
            f"the {config.train_split!r} split of {sequences.path}/{config.spacing} has no annotated pixel "
            "(every label is 255): the class weights and the loss need labels."
        )
    absent = [class_names[k] for k in np.flatnonzero(counts == 0)]
    if absent:
        notes.append(f"class(es) {', '.join(absent)} never occur in the training labels")
    frequencies = class_frequencies(torch.as_tensor(counts))
    provenance = {
        "inputs": provenance_inputs(**stores),
        "sequences_fingerprint": sequences_fingerprint(sequences.store),
    }
    return TrainingInputs(
        raw=raw.path,
        sequences=sequences.path,
        registration=registration_path,
        class_names=class_names,
        counts=[int(c) for c in counts],
        frequencies=[float(f) for f in frequencies],
        weights=_weights(config, raw, used, class_names, frequencies, notes),
        samples=samples,
        provenance=provenance,
        warnings=notes,
    )


# ------------------------------------------------------------------------------------------------- data


def make_dataset(
    inputs: TrainingInputs, config: TrainConfig, split: str, spacing: str | None = None, odometry: str | None = None
) -> SequenceDataset:
    """The network-ready dataset of one split: resized frames, Δ only for ST models, the last frame only for still
    ones (:func:`models.trained.network_dataset`, as evaluate reads it)."""
    registered = config.registered
    source = SequenceSource(
        inputs.raw,
        inputs.sequences,
        inputs.registration if registered else None,
        spacing or config.spacing,
        split,
        odometry or config.odometry,
    )
    return network_dataset(source, config.model, config.size, config.rgb_resize)


class SequenceDataModule(L.LightningDataModule):
    def __init__(self, config: TrainConfig, inputs: TrainingInputs):
        super().__init__()
        self.config = config
        self.inputs = inputs
        self.train_set: Dataset[dict[str, Any]] | None = None
        self.val_set: Dataset[dict[str, Any]] | None = None

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is None:
            train = make_dataset(self.inputs, self.config, self.config.train_split)
            val = make_dataset(self.inputs, self.config, self.config.val_split)
            self.train_set = CachedDataset(train) if self.config.cache else train
            self.val_set = CachedDataset(val) if self.config.cache else val

    def _rank(self) -> tuple[int, int]:
        """(global rank, world size) of this process: (0, 1) outside DDP or without a trainer."""
        trainer = getattr(self, "trainer", None)
        return (0, 1) if trainer is None else (int(trainer.global_rank), int(trainer.world_size))

    def _loader(
        self, dataset: Dataset[dict[str, Any]] | None, shuffle: bool, sampler: Sampler[int] | None = None
    ) -> DataLoader[dict[str, Any]]:
        assert dataset is not None, "setup() first"
        workers = self.config.num_workers
        return DataLoader(
            dataset,
            batch_size=self.config.batch_size,
            shuffle=shuffle if sampler is None else False,
            sampler=sampler,
            num_workers=workers,
            persistent_workers=workers > 0,
            pin_memory=torch.cuda.is_available() and self.config.accelerator != "cpu",
        )

    def train_dataloader(self) -> DataLoader[dict[str, Any]]:
        rank, world = self._rank()
        if world == 1:
            return self._loader(self.train_set, shuffle=True)
        assert self.train_set is not None, "setup() first"
        return self._loader(
            self.train_set, shuffle=True, sampler=train_sampler(self.train_set, rank, world, self.config.seed)
        )

    def val_dataloader(self) -> DataLoader[dict[str, Any]]:
        rank, world = self._rank()
        if world == 1:
            return self._loader(self.val_set, shuffle=False)
        assert self.val_set is not None, "setup() first"
        return self._loader(self.val_set, shuffle=False, sampler=ShardSampler(len(self.val_set), rank, world))  # type: ignore[arg-type]  # map-style datasets have __len__


# ------------------------------------------------------------------------------------------------- DDP


def train_sampler(dataset: Any, rank: int, world: int, seed: int) -> DistributedSampler[int]:
    """Rank ``rank``'s share of the training split: shuffled with ``seed`` and the epoch (Lightning calls
    ``set_epoch`` every epoch), the ranks' shares disjoint. ``drop_last``: the few samples past a multiple of
    ``world`` are left out of that epoch (a different few every epoch) rather than repeated on another rank."""
    return DistributedSampler(dataset, num_replicas=world, rank=rank, shuffle=True, seed=seed, drop_last=True)


class ShardSampler(Sampler[int]):
    """Validation under DDP: rank ``r`` of ``w`` reads samples ``r, r + w, r + 2w, ...``: every sample exactly once
    over the ranks, with no padding (``DistributedSampler`` repeats samples to even the shares out, which would count
    them twice in the summed confusion matrix)."""

    def __init__(self, size: int, rank: int, world: int) -> None:
        self.size, self.rank, self.world = size, rank, world

    def __iter__(self) -> Iterator[int]:
        return iter(range(self.rank, self.size, self.world))

    def __len__(self) -> int:
        return len(range(self.rank, self.size, self.world))


def rank_seed(seed: int, rank: int) -> int:
    """The seed of rank ``rank``'s random streams (dropout, any augmentation) after the network is built: derived
    from the base ``seed`` and the rank, so ranks differ and a rerun repeats them. The network's initialisation uses
    ``seed`` itself on every rank (DDP starts every rank from rank 0's weights anyway)."""
    return int(np.random.SeedSequence([seed, rank]).generate_state(1)[0])


def per_process_samples(samples: int, world: int) -> int:
    """Training samples one of ``world`` processes sees per epoch (:func:`train_sampler` drops the remainder)."""
    return samples if world == 1 else samples // world
