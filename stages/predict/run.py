"""The predict stage: a trained folder + recordings -> predictions.zarr (+ an overlay MCAP, an overlay video).

Every frame of every recording runs through the model in time order, one frame in and one label map out, with the
model's state carried from frame to frame (:mod:`stages.predict.stream`). ST models register the carried state
with Δ computed on the fly from the chosen pose source (``odometry``: the model's training one by default;
``none``: identity Δ, with a warning). The stage reads stores; ``croptrail predict --bag`` extracts (and refines) a bag
into temporaries first (:mod:`pipeline.predict_bag`) and names it as ``from_bag`` for the provenance.

Every check runs before the first frame is predicted; the store is written under a temporary name and renamed into
place (``create_store``), the MCAP and the video under temporary names renamed when every frame is done, so a
failed run leaves nothing behind (and earlier outputs intact).
"""

from __future__ import annotations

import hashlib
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from data_schema.dataset import RgbResize
from data_schema.poses import PosesStore
from data_schema.predictions import PredictedModel, PredictionsAttrs, PredictionsRootAttrs, PredictionsWriter
from data_schema.provenance import EXTRACT_RUN_KEY, provenance_inputs, require_same_extract_run
from data_schema.raw import RawRecording, RawStore
from data_schema.sequences import SequencesStore
from data_schema.storage.location import normalize
from data_schema.store import DEFAULT_SHARD_FRAMES, ZArray, create_store, read
from models.trained import check_classes, check_input_size, is_registered, load_trained, rgb_resize_of
from stages.predict.compare import ModeComparison, compare_modes, write_comparison
from stages.predict.config import PredictConfig
from stages.predict.errors import PredictError
from stages.predict.stream import DeltaSource, StreamStats, stream_recording
from stages.runtime import StageContext


@dataclass
class RecordingPrediction:
    name: str
    frames: int
    seconds: float
    #: time spent computing Δ, a part of ``seconds``
    registration_seconds: float
    invalid_pairs: int

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("inf")


@dataclass
class PredictSummary:
    out: str
    mcap: str | None
    video: str | None
    model: str
    model_name: str
    #: pose source of Δ (None: the model takes no Δ; "none": identity Δ)
    pose_source: str | None
    device: str
    size: tuple[int, int]
    recordings: list[RecordingPrediction]
    seconds: float
    warnings: list[str] = field(default_factory=list)
    #: streaming vs sequence mode (with --report)
    comparison: ModeComparison | None = None

    @property
    def frames(self) -> int:
        return sum(r.frames for r in self.recordings)

    @property
    def frames_per_second(self) -> float:
        """Streaming rate over every recording (Δ included; store and overlay writes included)."""
        seconds = sum(r.seconds for r in self.recordings)
        return self.frames / seconds if seconds > 0 else float("inf")

    @property
    def registration_ms_per_frame(self) -> float:
        return 1000 * sum(r.registration_seconds for r in self.recordings) / max(1, self.frames)


class OverlayWriter(Protocol):
    """A per-frame output beside the store (the MCAP; the video through :class:`_Unstamped`)."""

    def add(
        self, stamp_ns: int, rgb: NDArray[np.uint8], label: NDArray[np.uint8], confidence: NDArray[np.uint8]
    ) -> None: ...


def run(config: PredictConfig, ctx: StageContext | None = None) -> PredictSummary:
    ctx = ctx or StageContext.inline()
    started = time.perf_counter()
    notes: list[str] = []
    model_folder, out = check_request(config)
    if config.bag is not None:
        raise PredictError(
            f"the predict stage reads stores; the bag {config.bag} is extracted (and refined) first by `croptrail "
            "predict --bag` (pipeline.predict_bag.predict_on_bag). Call that, or pass --raw [--poses]. Nothing was "
            "written."
        )
    if config.report is not None and config.sequences is None:
        raise PredictError(
            "--report compares streaming with the paper's sequence mode on the samples of sequences.zarr: pass "
            "--raw with its --sequences (and --registration for ST models), not --bag."
        )
    device = _device(ctx.device if config.device == "auto" else config.device)
    network, meta = load_trained(model_folder, device, config.checkpoint)  # a TrainedModelError says what to do
    model_name = str(meta["model"])
    size = _size(config, meta, network, model_folder)
    source = _pose_source(config, meta, model_name, notes)
    for note in notes:
        ctx.progress.log(f"warning: {note}")
    if config.threads:
        torch.set_num_threads(config.threads)
    identity = PredictedModel(
        name=model_name,
        folder=str(model_folder),
        checkpoint=config.checkpoint,
        checkpoint_sha256=_sha256(model_folder / config.checkpoint),
        size=[size[0], size[1]],
        experiment=meta.get("experiment"),
        preset=meta.get("preset"),
    )
    results: list[RecordingPrediction] = []
    with (
        create_store(out, "predictions", root_attrs=PredictionsRootAttrs(identity)) as writer,
        ExitStack() as overlay_stack,  # exits first: the MCAP and video are renamed into place, or removed on error
    ):
        assert config.raw is not None  # check_request
        raw = RawStore.open(config.raw)
        poses = PosesStore.open(config.poses) if config.poses is not None else None
        extract_run = require_same_extract_run(raw.store, *([poses.store] if poses is not None else []))
        recordings = _selected(raw, config)
        more = _check_recordings(model_folder, meta, raw, recordings, size, source)
        for note in more:
            ctx.progress.log(f"warning: {note}")
        notes += more
        trajectories = {
            r.name: _trajectory(r, poses, source, raw.path, model_name) for r in recordings if source is not None
        }
        inputs = provenance_inputs(raw=raw.store, **({"poses": poses.store} if poses is not None else {}))
        if config.from_bag is not None:
            inputs = {"bag": {"path": config.from_bag}, **{k: {**v, "path": "(temporary)"} for k, v in inputs.items()}}
        writer.add_provenance(config=config.model_dump(mode="json"), inputs=inputs, **{EXTRACT_RUN_KEY: extract_run})
        classes = [str(c) for c in meta["classes"]]
        overlays = _open_overlays(config, classes, recordings, overlay_stack)
        for recording in recordings:
            results.append(
                _predict_recording(
                    PredictionsWriter(writer),
                    network,
                    model_name,
                    recording,
                    trajectories,
                    source,
                    classes,
                    size,
                    device,
                    overlays,
                    ctx,
                    rgb_resize_of(meta),
                )
            )
    comparison = None
    if config.report is not None:
        comparison = _compare(config, model_folder, out, config.raw, device)
    return PredictSummary(
        comparison=comparison,
        out=str(out),
        mcap=config.mcap,
        video=config.video,
        model=str(model_folder),
        model_name=model_name,
        pose_source=source,
        device=str(device),
        size=size,
        recordings=results,
        seconds=time.perf_counter() - started,
        warnings=notes,
    )


# ------------------------------------------------------------------------------------------------- checks


def _selected(raw: RawStore, config: PredictConfig) -> list[RawRecording]:
    """The recordings to predict: named ones, those of a split of sequences.zarr, or all."""
    names = list(raw.names)
    if config.recordings is not None:
        unknown = [n for n in config.recordings if n not in raw]
        if unknown:
            raise PredictError(f"{raw.path} has no recording(s) {unknown}; it has {names}.")
        names = [n for n in names if n in config.recordings]
    if config.split is not None:
        if config.sequences is None:
            raise PredictError(
                f"split {config.split!r} names the recordings of a split of sequences.zarr: pass --sequences too."
            )
        names = [n for n in names if n in recordings_of_split(SequencesStore.open(config.sequences), config.split)]
        if not names:
            raise PredictError(f"no recording of {raw.path} holds {config.split!r} samples in {config.sequences}.")
    return [raw.recording(n) for n in names]


def recordings_of_split(sequences: SequencesStore, split: str) -> set[str]:
    """Names of the recordings with at least one sample of ``split`` in any spacing group."""
    code = sequences.split_index(split)
    found: set[str] = set()
    for spacing in sequences.spacings:
        group = sequences.spacing(spacing)
        index = read(group.recording)[read(group.split) == code]
        found |= {sequences.recordings[int(i)] for i in np.unique(index)}
    return found


def _compare(
    config: PredictConfig, model_folder: Path, out: str, raw_path: str, device: torch.device
) -> ModeComparison:
    """Streaming (just written to ``out``) against sequence mode on ``split``, written to ``config.report``."""
    assert config.report is not None and config.sequences is not None  # _check_request
    comparison = compare_modes(
        model_folder,
        str(out),
        raw_path,
        config.sequences,
        config.registration,
        split=config.split or "eval",
        resamples=config.bootstrap,
        seed=config.bootstrap_seed,
        confidence=config.confidence,
        device=str(device),
    )
    write_comparison(comparison, config.report)
    return comparison


def check_request(config: PredictConfig) -> tuple[Path, str]:
    """The model folder and the output of a request whose inputs and outputs make sense together (or an error)."""
    if config.model_folder is None:
        raise PredictError(
            "no model given: pass --model <trained folder> (a `croptrail train` output holding model.json and "
            "best.ckpt, e.g. checkpoints/field/st-atte-random-refined/seed0), or --preset for the default "
            "pipeline's predict.experiment / predict.seed."
        )
    if (config.raw is None) == (config.bag is None):
        raise PredictError(
            "give the recordings to predict on either as --raw raw.zarr [--poses poses.zarr] or as --bag PATH"
            + (", not both" if config.raw is not None else "")
            + "."
        )
    if config.bag is not None and config.poses is not None:
        raise PredictError(
            "--poses goes with --raw: a bag is extracted and (for the refined trajectory) refined into temporaries "
            "of its own. Drop --poses, or extract and refine the bag yourself and pass --raw and --poses."
        )
    if config.out is None:
        raise PredictError("no output given: pass --out predictions.zarr.")
    for flag, path in (("--mcap", config.mcap), ("--video", config.video)):
        if path is not None and Path(path).is_dir():
            raise PredictError(f"{flag} {path} is a directory; name the file to write.")
    if config.mcap is not None and config.mcap == config.video:
        raise PredictError(f"--mcap and --video both name {config.mcap}; give each its own file.")
    return Path(config.model_folder), normalize(config.out)


def _device(choice: str) -> torch.device:
    if choice == "cuda" and not torch.cuda.is_available():
        raise PredictError("device 'cuda' was asked for, but torch sees no CUDA GPU here. Use --device cpu (or auto).")
    return torch.device("cuda" if choice == "cuda" or (choice == "auto" and torch.cuda.is_available()) else "cpu")


def _size(config: PredictConfig, meta: dict[str, Any], network: nn.Module, folder: Path) -> tuple[int, int]:
    if config.size is not None:
        size = (int(config.size[0]), int(config.size[1]))
    elif isinstance(meta.get("size"), list) and len(meta["size"]) == 2:
        size = (int(meta["size"][0]), int(meta["size"][1]))
    else:
        raise PredictError(f"{folder}/model.json records no input size; pass --size WIDTHxHEIGHT (multiples of 16).")
    check_input_size(network, size[1], size[0])  # a ModelError names the sizes that work
    return size


def _pose_source(config: PredictConfig, meta: dict[str, Any], model_name: str, notes: list[str]) -> str | None:
    """The pose source of Δ: None for a model without Δ; the requested one, else the one the model was trained with."""
    if not is_registered(model_name):
        if config.odometry is not None:
            notes.append(f"{model_name} takes no registration: --odometry {config.odometry} is not used")
        return None
    trained = meta.get("odometry")
    source = config.odometry or (str(trained) if trained else "refined")
    if source == "none":
        notes.append(
            f"{model_name} runs with identity Δ (--odometry none): the carried state is fused without registering it "
            "to the camera's motion, which the model was not trained for; expect worse predictions than with a pose "
            "source"
        )
    elif trained and source != trained:
        notes.append(f"{model_name} was trained with {trained} odometry and runs with {source}")
    return source


def _check_recordings(
    folder: Path,
    meta: dict[str, Any],
    raw: RawStore,
    recordings: list[RawRecording],
    size: tuple[int, int],
    source: str | None,
) -> list[str]:
    """Each recording is one the model can take: its class list (when it has one) and an image at least the network
    input's size; for Δ, depth in millimetres. Returns notes."""
    notes = []
    width, height = size
    trained_on, holds = meta.get("preset"), raw.setup.preset
    if trained_on is not None and holds is not None and trained_on != holds:
        raise PredictError(
            f"{folder} was trained on {trained_on!r} data (model.json preset), but {raw.path} holds {holds!r} data "
            f"(extract recorded it from the {raw.setup.source}): its fusion levels, classes and metric are the "
            f"{trained_on} setup's. Predict with a model trained on {holds} data (e.g. "
            f"checkpoints/{holds}/<experiment>/seed0), or on a {trained_on} store."
        )
    for recording in recordings:
        where = f"{raw.path}/{recording.name}"
        names = recording.attrs.class_names
        if names:
            check_classes(folder, meta, [names], where)  # a TrainedModelError: another data set
        else:
            notes.append(f"{where} carries no class list (unlabelled): the label ids are the model's {meta['classes']}")
        camera = recording.camera
        if camera.width < width or camera.height < height:
            raise PredictError(
                f"{where} has {camera.width}x{camera.height} images, smaller than the network input {width}x{height}: "
                "the model would see upsampled images unlike any it was trained on. Pass a smaller --size "
                f"(multiples of 16, at most {camera.width // 16 * 16}x{camera.height // 16 * 16})."
            )
        units = recording.attrs.depth_units or "mm"
        if source is not None and units != "mm":
            raise PredictError(
                f"{where}: depth_units is {units!r}; the registration reads uint16 millimetres (re-extract the "
                "recording)."
            )
    return notes


def _trajectory(
    recording: RawRecording, poses: PosesStore | None, source: str, raw_path: str, model_name: str
) -> NDArray[np.float64] | None:
    """The ``[frame, 4, 4]`` T_odom_base of ``source`` for one recording (None for identity Δ): from the poses store
    when it holds it, else (wheel, ground truth) from the raw store; a PredictError when neither does."""
    if source == "none":
        return None
    name = recording.name
    trajectory = None
    have: list[str] = []
    if poses is not None:
        if name not in poses:
            raise PredictError(
                f"{poses.path} has no recording {name!r} (it has {', '.join(poses.names)}): it was made from another "
                f"raw store than {raw_path}. Pass the poses store of this raw store (`croptrail refine`)."
            )
        refined = poses.recording(name)
        stamps, raw_stamps = read(refined.stamp_ns), read(recording.stamp_ns)
        if stamps.shape != raw_stamps.shape or not np.array_equal(stamps, raw_stamps):
            raise PredictError(
                f"{poses.path}/{name} has other frame stamps than {raw_path}/{name}: the stores do not belong "
                "together. Pass the poses store of this raw store (`croptrail refine`)."
            )
        have = refined.sources
        if source in have:
            trajectory = read(refined.trajectory(source))
    if trajectory is None and source == "wheel":
        trajectory = read(recording.wheel_pose)
    elif trajectory is None and source == "gt" and recording.gt_pose is not None:
        trajectory = read(recording.gt_pose)
    elif trajectory is None and source == "rgbd_odom" and recording.rgbd_odom_pose is not None:
        trajectory = read(recording.rgbd_odom_pose)  # the published layout's own, as refine passes it on
    if trajectory is None:
        held = (
            f"{poses.path} holds {', '.join(have) or 'none'} for it"
            if poses is not None
            else "no poses store was given"
        )
        raise PredictError(
            f"{model_name} is a spatial-temporal model: it registers its carried state with Δ from the {source!r} "
            f"trajectory, which recording {name!r} lacks ({held}; {raw_path} holds wheel"
            f"{', gt' if recording.gt_pose is not None else ''}). Pass --poses poses.zarr (the output of `croptrail "
            f"refine` on {raw_path}), choose an available source with --odometry, or run with identity Δ behind "
            "--odometry none (the model then sees no motion)."
        )
    trajectory = np.asarray(trajectory, dtype=np.float64)
    if len(trajectory) > 1 and not np.isfinite(trajectory).all(axis=(1, 2)).any():
        raise PredictError(
            f"the {source!r} trajectory of recording {name!r} has no finite pose, so no Δ can be computed. Choose "
            "another pose source with --odometry, or --odometry none for identity Δ."
        )
    return trajectory


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:16]


# ------------------------------------------------------------------------------------------------ outputs


def _open_overlays(
    config: PredictConfig, classes: list[str], recordings: list[RawRecording], stack: ExitStack
) -> list[OverlayWriter]:
    """The MCAP and video writers asked for, entered on ``stack`` (each writes under a temporary name, renamed when
    the stack closes without an error, removed otherwise). The MCAP's camera is the first recording's."""
    writers: list[OverlayWriter] = []
    first = recordings[0]
    if config.mcap is not None:
        from stages.predict.mcap_out import OverlayMcapWriter

        frame_id = str(first.attrs.frame_ids.get("camera") or "camera_color_optical_frame")
        writers.append(stack.enter_context(OverlayMcapWriter(config.mcap, first.camera, classes, frame_id=frame_id)))
    if config.video is not None:
        from stages.predict.video import OverlayVideoWriter

        video = stack.enter_context(OverlayVideoWriter(config.video, config.fps or _fps(recordings), classes))
        writers.append(_Unstamped(video))
    return writers


class _Unstamped:
    """A writer whose frames carry no stamp (the video: frames at a fixed rate) as an :class:`OverlayWriter`."""

    def __init__(self, writer: Any):
        self.writer = writer

    def add(
        self, stamp_ns: int, rgb: NDArray[np.uint8], label: NDArray[np.uint8], confidence: NDArray[np.uint8]
    ) -> None:
        self.writer.add(rgb, label, confidence)


def _fps(recordings: list[RawRecording]) -> float:
    """The camera rate: the median frame interval of the recordings (15 when no recording has two frames)."""
    steps = np.concatenate([np.diff(read(r.stamp_ns)) for r in recordings])
    steps = steps[steps > 0]
    return float(1e9 / np.median(steps)) if len(steps) else 15.0


class _Buffer:
    """Label and confidence frames collected into whole shards before they are written (no shard rewritten)."""

    def __init__(self, label: ZArray, confidence: ZArray, frames: int, height: int, width: int):
        self.arrays = (label, confidence)
        self.block = DEFAULT_SHARD_FRAMES
        self.data = (np.zeros((self.block, height, width), np.uint8), np.zeros((self.block, height, width), np.uint8))
        self.lo = 0
        self.count = 0
        self.frames = frames

    def put(self, frame: int, label: NDArray[np.uint8], confidence: NDArray[np.uint8]) -> None:
        assert frame == self.lo + self.count, "frames arrive in order"
        self.data[0][self.count] = label
        self.data[1][self.count] = confidence
        self.count += 1
        if self.count == self.block:
            self.flush()

    def flush(self) -> None:
        if self.count:
            for array, data in zip(self.arrays, self.data, strict=True):
                array[self.lo : self.lo + self.count] = data[: self.count]
            self.lo += self.count
            self.count = 0


def _predict_recording(
    writer: PredictionsWriter,
    network: nn.Module,
    model_name: str,
    recording: RawRecording,
    trajectories: dict[str, NDArray[np.float64] | None],
    source: str | None,
    classes: list[str],
    size: tuple[int, int],
    device: torch.device,
    overlays: list[OverlayWriter],
    ctx: StageContext,
    rgb_resize: RgbResize = "area",
) -> RecordingPrediction:
    width, height = size
    n = recording.frames
    stamps = read(recording.stamp_ns)
    label, confidence = writer.recording(recording.name, stamps, (width, height))
    buffer = _Buffer(label, confidence, n, height, width)

    def sink(frame: int, label: NDArray[np.uint8], confidence: NDArray[np.uint8], rgb: NDArray[np.uint8]) -> None:
        buffer.put(frame, label, confidence)
        for overlay in overlays:
            overlay.add(int(stamps[frame]), rgb, label, confidence)

    camera = recording.camera
    delta = None if source is None else DeltaSource(camera, trajectories[recording.name], size, device)
    task = ctx.progress.task(f"predict {recording.name}", total=n)
    try:
        stats: StreamStats = stream_recording(
            network, model_name, recording, delta, size, device, sink, task.advance, rgb_resize=rgb_resize
        )
    finally:
        task.close()
    buffer.flush()
    writer.finish(
        recording.name,
        PredictionsAttrs(
            class_names=classes,
            image_size=[width, height],
            frames=n,
            pose_source=source,
            source_size=[camera.width, camera.height],
            invalid_pairs=None if source is None else stats.invalid_pairs,
        ),
    )
    return RecordingPrediction(recording.name, n, stats.seconds, stats.registration_seconds, stats.invalid_pairs)
