"""The simulate stage: recordings in parallel, written under a temporary folder, then moved into place."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from data_schema.storage.atomic import atomic_directory
from data_schema.store import software_version
from stages.runtime import StageContext, map_ordered
from stages.simulate.config import SimulateConfig
from stages.simulate.errors import SimulateError
from stages.simulate.recording import RecordingJob, RecordingResult, simulate_recording

MANIFEST = "simulation.json"
PREVIEW_FRAMES = 4


@dataclass
class SimulationSummary:
    out: str
    recordings: list[RecordingResult]
    preview: str | None


def run(config: SimulateConfig, ctx: StageContext | None = None) -> SimulationSummary:
    """Write ``config.recordings`` bags to ``config.out``; the folder is replaced only on success."""
    ctx = ctx or StageContext.inline()
    out = Path(config.out)
    with atomic_directory(out, refuse=_check_destination) as tmp:
        jobs = [
            RecordingJob(
                config,
                index,
                str(tmp),
                keep_preview_frames=PREVIEW_FRAMES if index == 0 and config.preview else 0,
                render_threads=0 if config.recordings == 1 else 1,
            )
            for index in range(config.recordings)
        ]
        results = map_ordered(
            ctx.executor, simulate_recording, jobs, progress=ctx.progress, description=f"simulate {config.preset}"
        )
        _write_manifest(tmp / MANIFEST, config, results)
    results = [_moved(r, tmp, out) for r in results]
    preview = None
    if config.preview:
        from stages.simulate.preview import contact_sheet  # matplotlib only when asked for

        preview = contact_sheet(results[0].preview, config, Path(config.preview))
    for r in results:
        r.preview = []
    return SimulationSummary(out=str(out), recordings=results, preview=preview)


def _check_destination(out: Path) -> None:
    if out.exists() and not (out.is_dir() and ((out / MANIFEST).exists() or not any(out.iterdir()))):
        raise SimulateError(
            f"refusing to write bags to {out}: it exists and is not an earlier croptrail simulation "
            f"(no {MANIFEST} inside). Choose another --out or remove it yourself."
        )


def _moved(result: RecordingResult, tmp: Path, out: Path) -> RecordingResult:
    result.path = str(out / Path(result.path).relative_to(tmp))
    return result


def _write_manifest(path: Path, config: SimulateConfig, results: list[RecordingResult]) -> None:
    manifest = {
        "croptrail": software_version(),
        "config": config.model_dump(mode="json"),
        "recordings": [
            {k: v for k, v in asdict(r).items() if k not in ("preview", "path")} | {"bag": Path(r.path).name}
            for r in results
        ],
        "mean_slip_fraction": float(np.mean([r.slip_fraction for r in results])),
    }
    path.write_text(json.dumps(manifest, indent=2))
