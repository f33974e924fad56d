"""Import of the authors' published data set layout (BUP20 / SB20) into the same raw.zarr as bags.

Layout (reference-notes.md, "Published data layout"): ``<root>/<NAME>/<NAME>.yaml`` (image sets train/valid/eval
as COCO image ids, and the authors' class statistics) and ``<NAME>.json`` (COCO instance polygons); per recording
an image folder of RGB images named by timestamp, ``depth/`` with the same names (uint16 mm), ``params.yaml``
(``intrinsics`` 3x3, ``extrinsics`` 4x4 = camera in the robot frame), ``odometry.csv`` or ``poseDict.csv``
(wheel), ``rgbd_odom.csv`` (the authors' refined odometry, kept as a pose source of its own) and optionally
``robot_mask.png``, each in the image folder or the folder above (:mod:`stages.extract.layout_folders`). CSV
rows are ``ts, tx, ty, tz, qx, qy, qz, qw`` with ``ts`` the image file stem. The COCO file and the classes:
:mod:`stages.extract.layout_coco`.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any, cast

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from data_schema.geometry import interpolate_poses, make_pose
from data_schema.raw import RawAttrs, RawRecordingWriter
from data_schema.spec import UNLABELED
from data_schema.store import DEFAULT_SHARD_FRAMES
from stages.extract.config import ExtractConfig
from stages.extract.decode import depth_to_mm, imdecode_checked
from stages.extract.errors import ExtractError
from stages.extract.index import check_intrinsics
from stages.extract.layout_coco import UNKNOWN, CocoImage, Polygons, read_coco
from stages.extract.layout_folders import (
    PARAMS,
    WHEEL_CSVS,
    RecordingFolder,
    coco_candidates,
    find_recordings,
    first_three,
    inside_root,
    recording_name,
)
from stages.extract.recording import RecordingSummary
from stages.extract.tf import unit_quaternion

__all__ = ["LayoutJob", "describe_inputs", "import_layout_recording", "layout_jobs", "read_coco", "stamp_from_stem"]


def is_published_dataset(path: Path) -> bool:
    return path.is_dir() and (path / f"{path.name}.json").exists() and (path / f"{path.name}.yaml").exists()


_MAX_STAMP_NS = int(np.iinfo(np.int64).max)
_STAMP = re.compile(r"[0-9]+(\.[0-9]+)?")


def stamp_from_stem(stem: str) -> int:
    """Nanoseconds from a file stem: float seconds ('1587473227.5'), or an integer in s/ms/us/ns."""
    if not _STAMP.fullmatch(stem):
        raise ExtractError(f"image name {stem!r} is not a timestamp; the published layout names images by time stamp.")
    if "." in stem:
        whole, _, frac = stem.partition(".")
        stamp = int(whole) * 1_000_000_000 + int((frac + "000000000")[:9])
    else:
        value = int(stem)
        digits = len(stem.lstrip("0") or "0")
        scale = 1 if digits >= 18 else 1_000 if digits >= 15 else 1_000_000 if digits >= 12 else 1_000_000_000
        stamp = value * scale
    if stamp > _MAX_STAMP_NS:
        raise ExtractError(
            f"image name {stem!r} is a time stamp beyond {_MAX_STAMP_NS} ns (the year 2262, the most int64 "
            "nanoseconds hold); the published layout names images by their Unix time stamp."
        )
    return stamp


@dataclass(frozen=True)
class LayoutJob:
    root: str
    folder: RecordingFolder
    name: str
    config: ExtractConfig
    store_path: str
    class_names: list[str]
    #: per image file name of the folder: its COCO id, and its polygons
    image_ids: dict[str, int]
    polygons: dict[str, Polygons]
    image_sets: dict[str, list[int]]
    published: dict[str, Any]
    unknown_categories: list[str]
    #: notes about the data set as a whole (folders or COCO images skipped), reported with this recording
    notes: list[str]


def layout_jobs(root: Path, config: ExtractConfig, store_path: str) -> tuple[list[LayoutJob], list[str]]:
    """One job per recording folder of a published data set, its COCO images matched; every check that can fail
    on the data set as a whole runs here, before any frame is read."""
    coco = read_coco(root, config.class_names, config.preset)
    folders, incomplete = find_recordings(root)
    notes: list[str] = []
    skip = "--skip-incomplete (params extract.skip_incomplete)"
    if incomplete:
        described = "; ".join(f.describe(root) for f in incomplete)
        if not config.skip_incomplete:
            raise ExtractError(
                f"{root}: {len(incomplete)} image folder(s) cannot be imported: {described}. Each recording needs "
                "depth/ (frames of the images' names) and params.yaml in its image folder or the folder above. Add "
                f"the missing files, or pass {skip} to import the other recordings without them."
            )
        notes.append(f"skipped {len(incomplete)} incomplete image folder(s) ({skip}): {described}")
    if not folders:
        raise ExtractError(
            f"{root} looks like a published data set but holds no recording: no folder of time-stamped images with "
            "depth/ and params.yaml beside or above it."
        )
    files: dict[PurePosixPath, tuple[int, Path]] = {}
    for k, folder in enumerate(folders):
        for image in folder.image_files():
            inside_root(root, image, f"{folder.images}")
            files[folder.relative / image.name] = (k, image)
    matched: dict[int, tuple[int, str]] = {}
    claimed: dict[tuple[int, str], int] = {}
    unmatched: list[str] = []
    coco_file = root / f"{root.name}.json"
    for entry in coco.images:
        where = f"{coco_file}: image {entry.id}"
        hit = _match(root, entry, folders, files, where)
        if hit is None:
            unmatched.append(entry.path or entry.file_name)
            continue
        if hit in claimed:
            raise ExtractError(
                f"{coco_file}: images {claimed[hit]} and {entry.id} both name {folders[hit[0]].images / hit[1]}; each "
                "file may carry one annotation. Remove one of the entries."
            )
        claimed[hit] = entry.id
        matched[entry.id] = hit
    if unmatched:
        what = f"{len(unmatched)} of {len(coco.images)} COCO images of {coco_file} match no image on disk"
        if not config.skip_incomplete:
            raise ExtractError(
                f"{what} (by their 'path' after {root.name!r}, or 'file_name'): {first_three(unmatched)}. Check that "
                f"the data set is complete under {root}, or pass {skip} to import without them."
            )
        notes.append(f"{what}, imported without them ({skip}): {first_three(unmatched)}")
    jobs = []
    image_sets = {s: sorted(ids & set(matched)) for s, ids in coco.image_sets.items()}
    for k, folder in enumerate(folders):
        ids = {name: image_id for image_id, (f, name) in matched.items() if f == k}
        jobs.append(
            LayoutJob(
                root=str(root),
                folder=folder,
                name=recording_name(root, folder),
                config=config,
                store_path=store_path,
                class_names=coco.class_names,
                image_ids=ids,
                polygons={name: coco.polygons[i] for name, i in ids.items() if i in coco.polygons},
                image_sets=image_sets,
                published=coco.published,
                unknown_categories=coco.unknown_categories,
                notes=notes if k == 0 else [],
            )
        )
    return jobs, coco.class_names


def _match(
    root: Path,
    image: CocoImage,
    folders: list[RecordingFolder],
    files: dict[PurePosixPath, tuple[int, Path]],
    where: str,
) -> tuple[int, str] | None:
    """(recording, file name) of a COCO image: its root-relative candidates first, then ``file_name`` relative to
    a recording folder (two recordings holding that name is an error: the image would be ambiguous)."""
    for candidate in coco_candidates(root, image.file_name, image.path, where):
        if candidate in files:
            k, file = files[candidate]
            return k, file.name
        holders = [k for k, f in enumerate(folders) if f.relative / candidate in files]
        if len(holders) > 1:
            raise ExtractError(
                f"{where} ({candidate}) is claimed by {len(holders)} recordings: "
                f"{first_three(str(folders[k].relative) for k in holders)}. Give the COCO image its 'path' (after "
                f"{root.name!r}) or a file_name relative to the root, so that it names one file."
            )
        if holders:
            return holders[0], candidate.name
    return None


def _read_text(path: Path) -> str:
    try:
        return path.read_text()
    except (OSError, ValueError) as exc:  # ValueError: UnicodeDecodeError, a binary file
        raise ExtractError(f"cannot read {path}: {exc}") from None


def read_csv_poses(path: Path) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Rows ``ts, tx, ty, tz, qx, qy, qz, qw`` (a header line and blank lines skipped) as sorted stamps and poses."""
    rows = []
    for number, line in enumerate(_read_text(path).splitlines(), 1):
        parts = [p.strip() for p in line.replace(";", ",").split(",") if p.strip()]
        if not parts or not _is_number(parts[1] if len(parts) > 1 else "x"):
            continue  # header or blank line
        if len(parts) != 8:
            raise ExtractError(
                f"{path}:{number}: expected 8 columns 'ts, tx, ty, tz, qx, qy, qz, qw', got {len(parts)}."
            )
        if not all(_is_number(x) for x in parts[1:]):
            raise ExtractError(f"{path}:{number}: columns tx .. qw must be numbers, got {parts[1:]}.")
        values = np.array([float(x) for x in parts[1:]])
        if not np.isfinite(values).all() or unit_quaternion(values[3:]) is None:
            raise ExtractError(
                f"{path}:{number}: the pose {values.tolist()} is not finite or its quaternion is zero; fix the row."
            )
        rows.append((stamp_from_stem(parts[0]), values))
    if not rows:
        raise ExtractError(f"{path} holds no pose rows.")
    rows.sort(key=lambda r: r[0])
    stamps = np.array([r[0] for r in rows], dtype=np.int64)
    if np.any(np.diff(stamps) == 0):
        twice = int(stamps[1:][np.diff(stamps) == 0][0])
        raise ExtractError(f"{path} holds two rows with the stamp {twice} ns; each stamp may appear once.")
    values = np.array([r[1] for r in rows])
    quats = unit_quaternion(values[:, 3:7])
    assert quats is not None, "every row's quaternion was checked"
    return stamps, make_pose(Rotation.from_quat(quats).as_matrix(), values[:, :3])


def read_recording_params(path: Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(K, T_base_camera) from a recording's ``params.yaml`` (``intrinsics`` 3x3, ``extrinsics`` 4x4), or from
    that of a folder."""
    path = path / PARAMS if path.is_dir() else path
    fix = "params.yaml needs 'intrinsics' (3x3 pinhole matrix) and 'extrinsics' (4x4 rigid transform, camera in base)."
    try:
        params = yaml.safe_load(_read_text(path))
    except yaml.YAMLError as exc:
        raise ExtractError(f"{path} is not YAML: {exc}".replace("\n", " ")) from None
    if not isinstance(params, dict):
        raise ExtractError(f"{path} holds {type(params).__name__}, not a mapping. {fix}")
    try:
        K = np.asarray(params["intrinsics"], dtype=np.float64).reshape(-1)
        t = np.asarray(params["extrinsics"], dtype=np.float64).reshape(-1)
    except (KeyError, TypeError, ValueError) as exc:
        missing = f"has no {exc}" if isinstance(exc, KeyError) else f"{type(exc).__name__} {exc}"
        raise ExtractError(f"{path}: {missing}. {fix}") from None
    K = check_intrinsics(K, f"{path}: intrinsics", fix)
    if t.size != 16:
        raise ExtractError(f"{path}: extrinsics holds {t.size} values, 16 (4x4) expected. {fix}")
    T = t.reshape(4, 4)
    R = T[:3, :3]
    rigid = (
        np.isfinite(T).all()
        and np.allclose(T[3], [0.0, 0.0, 0.0, 1.0])
        and np.allclose(R @ R.T, np.eye(3), atol=1e-4)
        and np.linalg.det(R) > 0
    )
    if not rigid:
        raise ExtractError(
            f"{path}: extrinsics {T.tolist()} is not a rigid transform (finite, rotation orthonormal with det +1, "
            f"last row 0 0 0 1). {fix}"
        )
    return K, T


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def import_layout_recording(job: LayoutJob) -> RecordingSummary:
    rec, config = job.folder, job.config
    folder = rec.images
    K, T_base_camera = read_recording_params(rec.params)
    if rec.wheel_csv is None:
        raise ExtractError(
            f"{folder} has no wheel odometry ({' or '.join(WHEEL_CSVS)} in it or the folder above); every recording "
            "needs one."
        )
    wheel_csv = rec.wheel_csv
    images, stamps = _images_in_time_order(folder, rec.image_files())
    colour_messages = len(images)
    warnings = [*job.notes, "published layout: no IMU stream"]
    wheel_stamps, wheel_poses = read_csv_poses(wheel_csv)
    wheel_at, inside = interpolate_poses(wheel_stamps, wheel_poses, stamps, outside="drop")
    missing_depth = np.array([not (rec.depth / p.name).exists() for p in images])
    keep = inside & ~missing_depth
    warnings += _coverage_notes(wheel_csv, wheel_stamps, stamps, inside, "dropped")
    dropped = {
        k: int(v)
        for k, v in {
            "no depth image": missing_depth.sum(),
            "outside odometry coverage": (~inside & ~missing_depth).sum(),
        }.items()
        if v
    }
    images, stamps, wheel_at = [p for p, k in zip(images, keep, strict=True) if k], stamps[keep], wheel_at[keep]
    if not images:
        raise ExtractError(f"{folder}: no image is left ({dropped}).")
    for path in [*(rec.depth / p.name for p in images), *([rec.robot_mask] if rec.robot_mask else [])]:
        inside_root(Path(job.root), path, str(folder))
    writer = RawRecordingWriter.attach(job.store_path, job.name)
    first = _read_rgb(images[0])
    h, w = first.shape[:2]
    n = len(images)
    robot = _read_robot_mask(rec.robot_mask, (h, w)) if rec.robot_mask else None
    arrays = writer.frame_arrays(n, h, w)
    rgb, depth, label = arrays.rgb, arrays.depth, arrays.label
    # an image listed in the COCO file without polygons is annotated as all background
    labeled = np.array([p.name in job.image_ids or p.name in job.polygons for p in images])
    unknown_value = UNLABELED if config.unknown == "ignore" else 0
    tally = _LabelTally()
    for lo in range(0, n, DEFAULT_SHARD_FRAMES):
        batch = images[lo : lo + DEFAULT_SHARD_FRAMES]
        rgb[lo : lo + len(batch)] = np.stack([_read_rgb(p, (h, w)) for p in batch])
        depth[lo : lo + len(batch)] = np.stack([_read_depth(rec.depth / p.name, (h, w), config) for p in batch])
        if labeled[lo : lo + len(batch)].any():
            label[lo : lo + len(batch)] = np.stack(
                [
                    _label_map(job.polygons.get(p.name, []), (h, w), unknown_value, robot, tally)
                    if labeled[lo + k]
                    else np.full((h, w), UNLABELED, np.uint8)
                    for k, p in enumerate(batch)
                ]
            )
    writer.frame_table(stamps, labeled, wheel_at)
    writer.wheel(wheel_stamps, wheel_poses)
    if robot is not None:
        writer.robot_mask(robot)
    warnings += _label_notes(job, robot, tally, labeled)
    if rec.rgbd_csv is not None:
        rgbd_stamps, rgbd_poses = read_csv_poses(rec.rgbd_csv)
        rgbd_at, rgbd_inside = interpolate_poses(rgbd_stamps, rgbd_poses, stamps, outside="drop")
        warnings += _coverage_notes(rec.rgbd_csv, rgbd_stamps, stamps, rgbd_inside, "left without a pose (NaN)")
        writer.rgbd_odom_pose(rgbd_at)
    period = float(np.median(np.diff(stamps))) if n > 1 else 0.0
    summary = RecordingSummary(
        name=job.name,
        bag=str(folder),
        frames=n,
        labelled=int(labeled.sum()),
        colour_messages=colour_messages,
        dropped=dropped,
        colour_rate_hz=1e9 / period if period else 0.0,
        stamp_jitter_ms=float(np.std(np.diff(stamps)) / 1e6) if n > 2 else 0.0,
        odometry_coverage=float(inside.mean()),
        imu_samples=0,
        has_ground_truth=False,
        warnings=warnings,
    )
    frame_of_id = {job.image_ids[p.name]: f for f, p in enumerate(images) if p.name in job.image_ids}
    attrs = _layout_attrs(
        job,
        K=K,
        T_base_camera=T_base_camera,
        size=(w, h),
        wheel_csv=wheel_csv,
        frame_of_id=frame_of_id,
        summary=summary,
    )
    writer.finish(attrs)
    return summary


def _layout_attrs(
    job: LayoutJob,
    *,
    K: NDArray[np.float64],
    T_base_camera: NDArray[np.float64],
    size: tuple[int, int],
    wheel_csv: Path,
    frame_of_id: dict[Any, int],
    summary: RecordingSummary,
) -> RawAttrs:
    """The raw store's attributes of one imported recording: calibration, classes, the data set's image sets mapped
    to frame indices, where each stream came from."""
    rec = job.folder
    return RawAttrs(
        K=K.tolist(),
        distortion=[0.0] * 5,
        image_size=list(size),
        T_base_camera=T_base_camera.tolist(),
        records_T_base_imu=False,  # the published layout has no IMU
        class_names=job.class_names,
        frame_ids={"odom": "odom", "base": "base_link", "camera": "camera"},
        topics={"color": str(rec.relative), "depth": "depth/", "odom": wheel_csv.name},
        image_sets={s: sorted(frame_of_id[i] for i in ids if i in frame_of_id) for s, ids in job.image_sets.items()},
        depth_units="mm",
        source={"folder": str(rec.images)},
        summary=summary.stored(),
        published=job.published or None,
    )


def _label_notes(
    job: LayoutJob, robot: NDArray[np.bool_] | None, tally: _LabelTally, labeled: NDArray[np.bool_]
) -> list[str]:
    """What the labels' import changed: robot pixels set to ignore, 'unknown' pixels mapped."""
    config, notes = job.config, []
    if robot is not None:
        notes.append(
            f"{job.folder.robot_mask}: {int(robot.sum())} robot pixels per frame; {tally.robot_pixels} labelled "
            f"pixels of {int(labeled.sum())} labelled frames set to ignore (255)"
        )
    if job.unknown_categories and labeled.any():
        choice = "ignore (255)" if config.unknown == "ignore" else "background (0, as the authors' code)"
        notes.append(
            f"'unknown' ({', '.join(job.unknown_categories)}): {tally.unknown_pixels} pixels in "
            f"{tally.unknown_images} of {int(labeled.sum())} labelled images set to {choice} "
            f"(extract.unknown: {config.unknown})"
        )
    return notes


def _images_in_time_order(folder: Path, images: list[Path]) -> tuple[list[Path], NDArray[np.int64]]:
    """The images sorted by the stamp in their names (two with one stamp are refused: which comes first?)."""
    if len(images) < 2:
        raise ExtractError(f"{folder} holds {len(images)} images; need at least 2.")
    stamps = np.array([stamp_from_stem(p.stem) for p in images], dtype=np.int64)
    order = np.argsort(stamps, kind="stable")
    images, stamps = [images[i] for i in order], stamps[order]
    same = np.flatnonzero(np.diff(stamps) == 0)
    if same.size:
        first, second = images[same[0]].name, images[same[0] + 1].name
        raise ExtractError(f"{folder}: images {first} and {second} have the same time stamp; rename or remove one.")
    return images, stamps


@dataclass
class _LabelTally:
    """What the labels' import changed, for the recording's warnings."""

    unknown_pixels: int = 0
    unknown_images: int = 0
    robot_pixels: int = 0


def _label_map(
    polygons: Polygons, shape: tuple[int, int], unknown_value: int, robot: NDArray[np.bool_] | None, tally: _LabelTally
) -> NDArray[np.uint8]:
    """One labelled image's class map: its polygons rasterised, 'unknown' set to ``unknown_value``, the robot's
    pixels to ignore."""
    mask = _rasterise(polygons, shape)
    unknown = mask == UNKNOWN
    if unknown.any():
        tally.unknown_pixels += int(unknown.sum())
        tally.unknown_images += 1
        mask[unknown] = unknown_value
    if robot is not None:
        tally.robot_pixels += int((robot & (mask != UNLABELED)).sum())
        mask[robot] = UNLABELED
    return mask


def _coverage_notes(
    csv: Path, rows: NDArray[np.int64], stamps: NDArray[np.int64], inside: NDArray[np.bool_], outside: str
) -> list[str]:
    """An odometry CSV without a row for every image is no error, but the user hears how many and what happened."""
    no_row = ~np.isin(stamps, rows)
    if not no_row.any():
        return []
    between, beyond = int((no_row & inside).sum()), int((~inside).sum())
    return [
        f"{csv}: {int(no_row.sum())} of {len(stamps)} frames have no row: {between} interpolated between rows, "
        f"{beyond} outside the rows {outside}"
    ]


def _read_robot_mask(path: Path, size: tuple[int, int]) -> NDArray[np.bool_]:
    """``robot_mask.png``: non-zero pixels are parts of the robot in view (their labels become ignore)."""
    mask = _read_image(path, cv2.IMREAD_GRAYSCALE)
    if mask.shape != size:
        raise ExtractError(
            f"{path} is {mask.shape[1]}x{mask.shape[0]}, the images are {size[1]}x{size[0]}: the robot mask must "
            "have the images' size (non-zero = robot). Fix or remove it."
        )
    return np.asarray(mask > 0)


def _read_image(path: Path, flags: int) -> NDArray[Any]:
    """One image file, its size checked from the header before decoding (a corrupt header allocates nothing)."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ExtractError(f"cannot read {path}: {exc}") from None
    return imdecode_checked(data, flags, str(path))


def _read_rgb(path: Path, size: tuple[int, int] | None = None) -> NDArray[np.uint8]:
    image = _read_image(path, cv2.IMREAD_COLOR)
    if size and image.shape[:2] != size:
        raise ExtractError(
            f"{path} is {image.shape[1]}x{image.shape[0]}, the recording's first image is {size[1]}x{size[0]}."
        )
    return cast(NDArray[np.uint8], cv2.cvtColor(image, cv2.COLOR_BGR2RGB))  # OpenCV's stubs say only "Mat"


def _read_depth(path: Path, size: tuple[int, int], config: ExtractConfig) -> NDArray[np.uint16]:
    depth = _read_image(path, cv2.IMREAD_UNCHANGED)
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise ExtractError(f"{path} is not a single-channel uint16 depth PNG.")
    if depth.shape != size:
        raise ExtractError(
            f"{path} is {depth.shape[1]}x{depth.shape[0]} but its color image is {size[1]}x{size[0]}: "
            "depth must be aligned to color (the same size, pixel for pixel). Re-export the depth frames aligned to "
            "the color camera, or remove the recording."
        )
    return depth_to_mm(depth, "16UC1", config.depth_scale)


def _rasterise(polygons: Polygons, size: tuple[int, int]) -> NDArray[np.uint8]:
    """Background 0, then instances painted in annotation order (later ones on top, as COCO viewers do);
    ``unknown`` ones as :data:`~stages.extract.layout_coco.UNKNOWN`, mapped by the caller."""
    mask = np.zeros(size, dtype=np.uint8)
    for class_id, rings in polygons:
        cv2.fillPoly(mask, [np.round(r).astype(np.int32) for r in rings], int(class_id))
    return mask


def describe_inputs(inputs: Sequence[str]) -> tuple[list[Path], list[Path]]:
    """Split the inputs into published data set roots and everything else (bags). A folder holding data sets
    (``<root>/<NAME>/<NAME>.json``, the root the authors' loaders take) stands for them."""
    roots: list[Path] = []
    rest: list[Path] = []
    for item in inputs:
        path = Path(item)
        if is_published_dataset(path):
            roots.append(path)
            continue
        inside = sorted(p for p in path.iterdir() if is_published_dataset(p)) if path.is_dir() else []
        if inside:
            roots.extend(inside)
        else:
            rest.append(path)
    return roots, rest
