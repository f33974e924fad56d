"""The extract stage: every bag through the executor into one raw.zarr, written atomically."""

from __future__ import annotations

import json
import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import dataclass
from multiprocessing.managers import SyncManager
from pathlib import Path
from queue import Empty
from typing import Any

from data_schema.errors import CroptrailError
from data_schema.raw import RawRootAttrs, RawStore
from data_schema.store import create_store
from stages.extract.bagio import bag_size, find_bags, open_bag, recording_name
from stages.extract.config import PRESET_CLASSES, ExtractConfig
from stages.extract.discovery import TopicInfo, assign_roles, describe_topics
from stages.extract.errors import ExtractError
from stages.extract.layout import LayoutJob, describe_inputs, import_layout_recording, layout_jobs
from stages.extract.recording import ExtractJob, RecordingSummary, extract_recording
from stages.runtime import (
    InlineExecutor,
    NullProgress,
    ProgressTask,
    StageContext,
    exit_with,
    map_ordered,
    preset_bags,
    preset_store,
)

#: Class names of the simulator's presets, read from its manifest when params give none.
SIMULATOR_MANIFEST = "simulation.json"


@dataclass(frozen=True)
class ReplacedStore:
    """The raw store that was at ``out`` before this run: its recordings, and those the new store lacks."""

    path: str
    recordings: list[str]
    dropped: list[str]


class ExtractSummary(list[RecordingSummary]):
    """The recordings extracted, in input order (a list, as before), with where they went and what was replaced."""

    def __init__(
        self,
        recordings: list[RecordingSummary],
        out: str,
        replaced: ReplacedStore | None = None,
        setup: RawRootAttrs | None = None,
    ):
        super().__init__(recordings)
        self.out = out
        self.replaced = replaced
        #: the data set kind recorded in the store (preset and how it was known)
        self.setup = setup or RawRootAttrs(None, "none")

    @property
    def recordings(self) -> list[RecordingSummary]:
        return list(self)


@dataclass(frozen=True)
class _Source:
    """What the bags say about themselves: the simulator preset of their folder, and their class list."""

    preset: str | None
    class_names: list[str] | None


def run(config: ExtractConfig, ctx: StageContext | None = None) -> ExtractSummary:
    """Bags and published-layout data sets alike become one group per recording of one raw.zarr."""
    ctx = ctx or StageContext.inline()
    roots, others = describe_inputs(_inputs(config))
    bags = find_bags([str(p) for p in others]) if others else []
    sources = {b: _source_of(b, config) for b in bags}
    class_names = _one_class_list(sources, config)
    out = _output(config, sources)
    replaced = _previous(out)
    provenance = {
        "config": config.model_dump(mode="json"),
        "inputs": [{"path": str(b), "size_bytes": bag_size(b)} for b in [*bags, *roots]],
    }
    with create_store(out, "raw", provenance=provenance) as writer:
        jobs: list[ExtractJob | LayoutJob] = [
            ExtractJob(str(b), recording_name(b), config, str(writer.tmp_path), class_names) for b in bags
        ]
        for root in roots:
            jobs.extend(layout_jobs(root, config, str(writer.tmp_path))[0])
        names = [job.name for job in jobs]
        if len(set(names)) != len(names):
            raise ExtractError(
                f"several inputs would become the same recording {sorted({n for n in names if names.count(n) > 1})}."
            )
        summaries = run_jobs(jobs, ctx)
        writer.add_provenance(recordings=[s.name for s in summaries])
        setup = store_setup(config, sources, [list(j.class_names or []) for j in jobs])
        writer.set_root_attrs(setup)
    if replaced is not None:
        new = {s.name for s in summaries}
        replaced = ReplacedStore(replaced.path, replaced.recordings, [n for n in replaced.recordings if n not in new])
    return ExtractSummary(summaries, out, replaced, setup)


def store_setup(config: ExtractConfig, sources: dict[Path, _Source], class_lists: list[list[str]]) -> RawRootAttrs:
    """The data set kind the store records: ``--preset``, else the simulator preset the bags were made with, else
    the preset whose class list the data have (e.g. a published SB20 imported with background, crop, weed), else
    none (the class list stays as given; the later stages then ask for --preset)."""
    if config.preset is not None:
        return RawRootAttrs(config.preset, "--preset")
    made_with = {s.preset for s in sources.values() if s.preset is not None}
    if len(made_with) == 1:
        return RawRootAttrs(made_with.pop(), "simulator manifest")
    lists = {tuple(c) for c in class_lists if c}
    if len(lists) == 1:
        (classes,) = lists
        for preset, names in PRESET_CLASSES.items():
            if list(classes) == names:
                return RawRootAttrs(preset, "class list")
    return RawRootAttrs(None, "none")


def _inputs(config: ExtractConfig) -> list[str]:
    """The inputs given, else the preset's bag folder; neither is an error that says what to pass."""
    if config.inputs:
        return list(config.inputs)
    if config.preset is not None:
        folder = preset_bags(config.preset)
        if not Path(folder).exists():
            raise ExtractError(
                f"no bags given, and the {config.preset} preset's bag folder {folder}/ does not exist. Simulate it "
                f"first (croptrail simulate --preset {config.preset}), or pass bag files or folders. Nothing was "
                "written."
            )
        return [folder]
    raise ExtractError(
        "no bags given: pass bag files, ROS2 bag folders, .mcap files or folders of them (e.g. croptrail extract "
        f"{preset_bags('field')} --out {preset_store('field', 'raw')}), or --preset field to read "
        f"{preset_bags('field')}/ (params extract.inputs)."
    )


def _source_of(bag: Path, config: ExtractConfig) -> _Source:
    manifest = bag.parent / SIMULATOR_MANIFEST
    preset = None
    if manifest.exists():
        preset = json.loads(manifest.read_text()).get("config", {}).get("preset")
    classes = config.class_names or PRESET_CLASSES.get(preset or "")
    return _Source(preset if preset in PRESET_CLASSES else None, list(classes) if classes else None)


def _one_class_list(sources: dict[Path, _Source], config: ExtractConfig) -> list[str] | None:
    """One store, one class list: bags of different presets or class lists are refused; a bag whose folder has no
    simulator manifest (and params give no list) takes the list of the others."""
    known = {b: s for b, s in sources.items() if s.class_names is not None}
    kinds = {(s.preset, tuple(s.class_names or ())) for s in known.values()}
    if len(kinds) > 1:
        groups: dict[tuple[str | None, tuple[str, ...]], list[str]] = {}
        for bag, s in known.items():
            groups.setdefault((s.preset, tuple(s.class_names or ())), []).append(str(bag))
        described = "; ".join(
            f"{', '.join(b)}: preset {p or 'none'}, class names {list(c) if c else 'none'}"
            for (p, c), b in groups.items()
        )
        raise ExtractError(
            f"the bags given hold different data sets, which one raw store cannot mix ({described}). Extract each "
            "preset into its own store (e.g. croptrail extract data/bags/field --out data/field/raw.zarr)"
            + ("" if config.class_names else ", or set params extract.class_names if they really share one list")
            + "."
        )
    return next(iter(known.values())).class_names if known else config.class_names


def _output(config: ExtractConfig, sources: dict[Path, _Source]) -> str:
    """``--out``, else ``data/<preset>/raw.zarr`` of ``--preset`` or of the simulator preset the bags were made with."""
    made_with = {s.preset for s in sources.values() if s.preset is not None}
    if config.preset is not None and made_with and made_with != {config.preset}:
        raise ExtractError(
            f"--preset {config.preset}, but the bags were simulated with preset {', '.join(sorted(made_with))} "
            f"(their {SIMULATOR_MANIFEST}). Give the bags' own preset, or --out for another layout. Nothing was "
            "written."
        )
    if config.out is not None:
        return config.out
    preset: str | None = config.preset
    if preset is None and len(made_with) == 1:
        (preset,) = made_with
    if preset is None:
        raise ExtractError(
            "no output given: pass --out PATH (a new raw.zarr), or --preset field|glasshouse to write "
            f"{preset_store('<preset>', 'raw')} (params extract.out)."
        )
    return preset_store(preset, "raw")


def _previous(out: str) -> ReplacedStore | None:
    """The raw store already at ``out`` (that this run replaces), or None; what is there otherwise is create_store's."""
    if not Path(out).exists():
        return None
    try:
        names = RawStore.open(out).names
    except CroptrailError:
        return None
    return ReplacedStore(out, list(names), [])


# ------------------------------------------------------------------------------------------- progress


def _frames_of(job: ExtractJob | LayoutJob) -> int:
    """Colour frames a job will read, known before decoding: the bag index's message count, or the image files."""
    if isinstance(job, LayoutJob):
        return len(job.folder.image_files())
    try:
        with open_bag(Path(job.bag)) as reader:
            msgtypes = {c.topic: c.msgtype for c in reader.connections}
            topic = assign_roles(msgtypes, job.config.topics.model_dump()).get("color")
            return sum(c.msgcount for c in reader.connections if c.topic == topic)
    except ExtractError:  # the job itself reports a damaged bag, with its own message
        return 0


def run_jobs(jobs: list[ExtractJob | LayoutJob], ctx: StageContext) -> list[RecordingSummary]:
    """Every job on the executor; the progress counts colour frames (shard by shard where the jobs run here or in
    a local pool, job by job on a cluster), so its ETA means something from the first shard on."""
    frames = [_frames_of(job) for job in jobs]
    task = ctx.progress.task(f"extract {len(jobs)} recording(s), frames", total=sum(frames))
    try:
        if isinstance(ctx.executor, InlineExecutor):
            done = []
            for job, n in zip(jobs, frames, strict=True):
                counter = _Counter(task.advance)
                done.append(_extract_one(job, counter))
                task.advance(max(0, n - counter.count))  # frames read but dropped by the synchronisation
            return done
        if ctx.workers > 0:
            return _in_local_pool(jobs, frames, ctx, task)
        summaries = []
        for summary, n in zip(
            map_ordered(ctx.executor, _extract_one, jobs, progress=NullProgress(), description=""), frames, strict=True
        ):
            task.advance(n)
            summaries.append(summary)
        return summaries
    finally:
        task.close()


class _Counter:
    def __init__(self, advance: Callable[[int], None]):
        self.count = 0
        self._advance = advance

    def __call__(self, n: int) -> None:
        self.count += n
        self._advance(n)


def _in_local_pool(
    jobs: list[ExtractJob | LayoutJob], frames: list[int], ctx: StageContext, task: ProgressTask
) -> list[RecordingSummary]:
    """Jobs in the local process pool; each reports the frames of every shard it writes through a manager queue."""
    # forkserver, not fork: a forked manager would inherit the main process's descriptors (the pool's liveness pipe)
    # and keep the workers of a killed run alive, writing on
    # and the manager ends with the main process (exit_with): a kill -9 of the command must not leave it idling
    manager = SyncManager(ctx=multiprocessing.get_context("forkserver"))
    manager.start(initializer=exit_with, initargs=(os.getpid(),))
    with manager:
        queue = manager.Queue()
        futures = {ctx.executor.submit(_extract_reporting, job, k, queue): k for k, job in enumerate(jobs)}
        results: list[RecordingSummary | None] = [None] * len(jobs)
        reported = [0] * len(jobs)
        try:
            pending = set(futures)
            while pending:
                finished, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                _drain(queue, reported, task)
                for future in finished:
                    k = futures[future]
                    results[k] = future.result()
                    _drain(queue, reported, task)
                    task.advance(max(0, frames[k] - reported[k]))
                    reported[k] = frames[k]
        except BaseException:
            for future in futures:
                future.cancel()
            raise
    return [r for r in results if r is not None]


def _drain(queue: Any, reported: list[int], task: ProgressTask) -> None:
    while True:
        try:
            k, n = queue.get_nowait()
        except Empty:
            return
        reported[k] += n
        task.advance(n)


def _extract_reporting(job: ExtractJob | LayoutJob, k: int, queue: Any) -> RecordingSummary:
    return _extract_one(job, lambda n: queue.put((k, n)))


def _extract_one(job: ExtractJob | LayoutJob, on_frames: Callable[[int], None] | None = None) -> RecordingSummary:
    return import_layout_recording(job) if isinstance(job, LayoutJob) else extract_recording(job, on_frames)


def list_topics_of(inputs: list[str], config: ExtractConfig) -> dict[str, list[TopicInfo]]:
    """The topics of every bag the inputs name (files, ROS2 bag folders, folders of bags, globs), bag by bag."""
    if not inputs:
        raise ExtractError("--list-topics lists the topics of the bags given as arguments: name at least one bag.")
    return {str(bag): list_topics(str(bag), config) for bag in find_bags(inputs, unique_names=False)}


def list_topics(bag: str, config: ExtractConfig) -> list[TopicInfo]:
    """Every topic of one bag with type, count, rate and the role extract would give it."""
    path = Path(bag)
    with open_bag(path) as reader:
        msgtypes = {c.topic: c.msgtype for c in reader.connections}
        counts: dict[str, int] = {}
        for c in reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
        roles = assign_roles(msgtypes, config.topics.model_dump())
        return describe_topics(msgtypes, counts, reader.duration / 1e9, roles)
