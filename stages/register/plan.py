"""Everything ``croptrail register`` checks before computing a single shift matrix.

The three input stores must describe the same frames (same extract run), the requested pose sources
must exist, every frame a sample names must exist, and every pose used must be a finite rigid
transform. Each failure is one clear paragraph naming the store, recording, source or frame.
Only small arrays are read here (frame indices, stamps, poses), never images.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from data_schema.camera import Camera
from data_schema.poses import PosesStore
from data_schema.provenance import (
    EXTRACT_RUN_KEY,
    provenance_inputs,
    require_same_extract_run,
    sequences_fingerprint,
)
from data_schema.raw import RawStore
from data_schema.registration import shift_scale
from data_schema.sequences import SequencesStore, SpacingAttrs
from data_schema.spec import POSE_SOURCES
from data_schema.store import read
from stages.register.config import RegisterConfig
from stages.register.errors import RegisterError

#: Tolerance of the rigidity test on stored poses (|R^T R - I|, |det R - 1|, bottom row).
RIGID_TOLERANCE = 1e-6


@dataclass
class Plan:
    sources: list[str]
    spacings: list[str]
    #: sequences.zarr's recording list: sample ``recording`` indices point into it
    recordings: list[str]
    cameras: dict[str, Camera]
    width: int
    height: int
    length: int
    scale: float
    #: spacing -> (recording [sample], frames [sample, N])
    samples: dict[str, tuple[NDArray[np.int32], NDArray[np.int32]]]
    #: spacing -> the sampling attributes of its sequences.zarr group (copied into the registration's)
    spacing_attrs: dict[str, SpacingAttrs]
    provenance: dict[str, Any]
    warnings: list[str] = field(default_factory=list)

    @property
    def pairs(self) -> int:
        return sum(len(f) * (self.length - 1) for _, f in self.samples.values()) * len(self.sources)


def plan_registration(config: RegisterConfig) -> Plan:
    raw = RawStore.open(config.raw)
    poses = PosesStore.open(config.poses)
    sequences = SequencesStore.open(config.sequences)
    extract_run = require_same_extract_run(raw.store, sequences.store, poses.store)
    notes: list[str] = []

    recordings = sequences.recordings
    for name in recordings:
        if name not in raw:
            raise RegisterError(
                f"{config.sequences} names recording {name!r}, which {config.raw} does not hold (it has "
                f"{', '.join(raw.names)}): the stores come from different extract runs. Re-run `croptrail sequences`."
            )
    spacings = _spacings(config, sequences)
    samples = {s: _samples(config, sequences, raw, recordings, s) for s in spacings}
    used = sorted({recordings[r] for rec, _ in samples.values() for r in np.unique(rec)})
    if not used:
        raise RegisterError(f"{config.sequences} holds no samples in {', '.join(spacings)}: nothing to register.")
    lengths = {int(f.shape[1]) for _, f in samples.values()}
    if len(lengths) != 1 or min(lengths) < 2:
        raise RegisterError(
            f"{config.sequences}: the spacing modes {spacings} have sample lengths {sorted(lengths)}; "
            "register needs one common length of at least 2."
        )
    width, height = _image_size(config, raw, used)
    cameras = {name: _camera(config, raw, poses, name, notes) for name in used}
    _check_poses_match_raw(config, raw, poses, used)
    sources = _sources(config, poses, used, notes)
    for source in sources:
        for name in used:
            frames = sorted({int(f) for rec, fr in samples.values() for f in fr[rec == recordings.index(name)].ravel()})
            _check_rigid(
                np.asarray(read(poses.recording(name).trajectory(source)), dtype=np.float64),
                frames,
                f"{config.poses}: pose source {source!r} of recording {name}",
            )
    provenance = {
        "config": config.model_dump(mode="json"),
        "inputs": provenance_inputs(raw=raw.store, poses=poses.store, sequences=sequences.store),
        EXTRACT_RUN_KEY: extract_run,
        "sequences_fingerprint": sequences_fingerprint(sequences.store),
        "poses_fingerprint": _poses_fingerprint(poses, used, sources),
    }
    spacing_attrs = {s: sequences.spacing(s).attrs for s in spacings}
    return Plan(
        sources=sources,
        spacings=spacings,
        recordings=recordings,
        cameras=cameras,
        width=width,
        height=height,
        length=lengths.pop(),
        scale=shift_scale(width, height),
        samples=samples,
        spacing_attrs=spacing_attrs,
        provenance=provenance,
        warnings=notes,
    )


def _spacings(config: RegisterConfig, sequences: SequencesStore) -> list[str]:
    available = sequences.spacings
    if config.spacings is None:
        return available
    missing = [s for s in config.spacings if s not in available]
    if missing:
        raise RegisterError(
            f"{config.sequences} has no spacing mode {', '.join(map(repr, missing))}; it has: {', '.join(available)}."
        )
    return list(dict.fromkeys(config.spacings))


def _samples(
    config: RegisterConfig, sequences: SequencesStore, raw: RawStore, recordings: list[str], spacing: str
) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
    group = sequences.spacing(spacing)
    rec = np.asarray(read(group.recording), dtype=np.int64)
    frames = np.asarray(read(group.frames), dtype=np.int64)
    bad_rec = np.flatnonzero((rec < 0) | (rec >= len(recordings)))
    if len(bad_rec):
        k = int(bad_rec[0])
        raise RegisterError(
            f"{config.sequences}/{spacing}: sample {k} names recording #{rec[k]}, but the store lists "
            f"{len(recordings)} recording(s). The sequences store is damaged; re-run `croptrail sequences`."
        )
    for r, name in enumerate(recordings):
        mine = rec == r
        if not mine.any():
            continue
        n = raw.recording(name).frames
        bad = mine[:, None] & ((frames < 0) | (frames >= n))
        if bad.any():
            k, p = (int(x) for x in np.argwhere(bad)[0])
            raise RegisterError(
                f"{config.sequences}/{spacing}: sample {k} references frame {frames[k, p]} of recording {name}, which "
                f"has frames 0..{n - 1} in {config.raw}. The sequences were drawn from other frames; re-run "
                "`croptrail sequences` on this raw store."
            )
    return rec.astype(np.int32), frames.astype(np.int32)


def _image_size(config: RegisterConfig, raw: RawStore, used: list[str]) -> tuple[int, int]:
    sizes = {}
    for name in used:
        recording = raw.recording(name)
        units = recording.attrs.depth_units or "mm"
        if units != "mm":
            raise RegisterError(f"{config.raw}/{name}: depth_units is {units!r}; register reads uint16 millimetres.")
        _, h, w = recording.depth.shape
        sizes[name] = (int(w), int(h))
    distinct = set(sizes.values())
    if len(distinct) != 1:
        listing = ", ".join(f"{n} {w}x{h}" for n, (w, h) in sizes.items())
        raise RegisterError(
            f"{config.raw}: the recordings used have different image sizes ({listing}); one registration store holds "
            "one size. Draw sequences per size (one raw store each)."
        )
    return distinct.pop()


def _camera(config: RegisterConfig, raw: RawStore, poses: PosesStore, name: str, notes: list[str]) -> Camera:
    camera = raw.recording(name).camera
    K, E = camera.K, camera.T_base_camera
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise RegisterError(f"{config.raw}/{name}: the intrinsics K {K.tolist()} are not a valid pinhole matrix.")
    _check_rigid(E[None], [0], f"{config.raw}/{name}: T_base_camera")
    if name in poses:
        E_poses = poses.recording(name).T_base_camera
        if E_poses.shape != (4, 4) or not np.allclose(E_poses, E, atol=1e-6):
            raise RegisterError(
                f"{config.poses}/{name} was refined with another camera extrinsic (T_base_camera) than {config.raw} "
                "holds: the stores do not belong together. Re-run `croptrail refine` on this raw store."
            )
    if camera.has_distortion:
        notes.append(
            f"{name}: the camera has lens distortion {camera.distortion.tolist()}; shift matrices use the pinhole "
            "model (undistorted images are assumed)"
        )
    return camera


def _check_poses_match_raw(config: RegisterConfig, raw: RawStore, poses: PosesStore, used: list[str]) -> None:
    for name in used:
        if name not in poses:
            raise RegisterError(
                f"{config.poses} has no recording {name!r} (it has {', '.join(poses.names)}): it was made from another "
                f"raw store than {config.raw}. Re-run `croptrail refine`."
            )
        raw_stamps = read(raw.recording(name).stamp_ns)
        pose_stamps = read(poses.recording(name).stamp_ns)
        if raw_stamps.shape != pose_stamps.shape or not np.array_equal(raw_stamps, pose_stamps):
            raise RegisterError(
                f"{config.poses}/{name} has {len(pose_stamps)} frame stamps that differ from the {len(raw_stamps)} of "
                f"{config.raw}/{name}: the stores come from different extract runs (provenance mismatch), so pose k "
                "would not belong to frame k. Re-run `croptrail refine` on this raw store."
            )


def _sources(config: RegisterConfig, poses: PosesStore, used: list[str], notes: list[str]) -> list[str]:
    have = {name: poses.recording(name).sources for name in used}
    if config.sources is not None:
        for source in config.sources:
            lacking = [n for n in used if source not in have[n]]
            if lacking:
                raise RegisterError(
                    f"{config.poses} lacks the pose source {source!r} for recording {lacking[0]}"
                    + (f" (and {len(lacking) - 1} more)" if len(lacking) > 1 else "")
                    + f"; it has: {', '.join(have[lacking[0]]) or 'none'}. Leave {source!r} out of --sources."
                )
        return list(config.sources)
    common = [s for s in POSE_SOURCES if all(s in have[n] for n in used)]
    partial = [s for s in POSE_SOURCES if s not in common and any(s in have[n] for n in used)]
    for source in partial:
        notes.append(f"pose source {source!r} is missing for some recordings and is left out")
    if not common:
        raise RegisterError(
            f"{config.poses}: no pose source ({', '.join(POSE_SOURCES)}) is present for every recording used."
        )
    return common


def _check_rigid(T: NDArray[np.float64], frames: list[int], what: str) -> None:
    """Every ``T[f]`` for ``f`` in ``frames`` must be a finite rigid transform; the error names the first bad frame."""
    if not frames:
        return
    sel = T[np.asarray(frames)]
    finite = np.isfinite(sel).all(axis=(1, 2))
    R = np.where(finite[:, None, None], sel[:, :3, :3], np.eye(3))
    orth = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bottom = np.abs(np.where(finite[:, None], sel[:, 3], [0, 0, 0, 1]) - [0, 0, 0, 1]).max(axis=1)
    bad = ~finite | (orth > RIGID_TOLERANCE) | (np.abs(det - 1) > RIGID_TOLERANCE) | (bottom > RIGID_TOLERANCE)
    if not bad.any():
        return
    k = int(np.argmax(bad))
    frame = frames[k]
    if not finite[k]:
        reason = "it holds NaN or infinite values (no pose known there)"
    elif bottom[k] > RIGID_TOLERANCE:
        reason = f"its bottom row is {sel[k, 3].tolist()}, not [0, 0, 0, 1]"
    else:
        reason = f"its rotation is not orthonormal (|R^T R - I| = {orth[k]:.2e}, det R = {det[k]:.6f})"
    raise RegisterError(
        f"{what}: the pose of frame {frame} is not a rigid transform: {reason}"
        + (f" ({int(bad.sum())} of the {len(frames)} frames used are bad)" if bad.sum() > 1 else "")
        + ". Fix or re-run the stage that wrote it, or leave this pose source out (--sources)."
    )


def _poses_fingerprint(poses: PosesStore, used: list[str], sources: list[str]) -> str:
    digest = hashlib.sha256()
    for name in used:
        for source in sources:
            digest.update(f"{name}/{source}".encode())
            digest.update(np.ascontiguousarray(read(poses.recording(name).trajectory(source)), dtype="<f8").tobytes())
    return digest.hexdigest()[:16]
