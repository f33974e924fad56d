"""The extract stage: every bag through the executor into one raw.zarr, written atomically."""

from __future__ import annotations

import json
from pathlib import Path

from data_schema.store import create_store
from stages.extract.bagio import bag_size, find_bags, open_bag, recording_name
from stages.extract.config import ExtractConfig
from stages.extract.discovery import TopicInfo, assign_roles, describe_topics
from stages.extract.errors import ExtractError
from stages.extract.layout import LayoutJob, describe_inputs, import_layout_recording, layout_jobs
from stages.extract.recording import ExtractJob, RecordingSummary, extract_recording
from stages.runtime import StageContext, map_ordered

#: Class names of the simulator's presets, read from its manifest when params give none.
SIMULATOR_MANIFEST = "simulation.json"
PRESET_CLASSES = {"field": ["background", "crop", "weed"], "glasshouse": ["background", "fruit"]}


def run(config: ExtractConfig, ctx: StageContext | None = None) -> list[RecordingSummary]:
    """Bags and published-layout data sets alike become one group per recording of one raw.zarr."""
    ctx = ctx or StageContext.inline()
    roots, others = describe_inputs(config.inputs)
    bags = find_bags([str(p) for p in others]) if others else []
    class_names = config.class_names or _classes_from_manifest(bags)
    provenance = {
        "config": config.model_dump(mode="json"),
        "inputs": [{"path": str(b), "size_bytes": bag_size(b)} for b in [*bags, *roots]],
    }
    with create_store(config.out, "raw", provenance=provenance) as writer:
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
        summaries = map_ordered(
            ctx.executor, _extract_one, jobs, progress=ctx.progress, description=f"extract {len(jobs)} recording(s)"
        )
        writer.add_provenance(recordings=[s.name for s in summaries])
    return summaries


def _extract_one(job: ExtractJob | LayoutJob) -> RecordingSummary:
    return import_layout_recording(job) if isinstance(job, LayoutJob) else extract_recording(job)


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


def _classes_from_manifest(bags: list[Path]) -> list[str] | None:
    for folder in dict.fromkeys(b.parent for b in bags):
        manifest = folder / SIMULATOR_MANIFEST
        if manifest.exists():
            preset = json.loads(manifest.read_text()).get("config", {}).get("preset")
            if preset in PRESET_CLASSES:
                return PRESET_CLASSES[preset]
    return None
