"""Import of the authors' published data set layout (BUP20 / SB20) into the same raw.zarr as bags.

Layout (reference-notes.md): ``<root>/<NAME>/<NAME>.yaml`` (image sets train/valid/eval as COCO image
ids) and ``<NAME>.json`` (COCO instance polygons); one folder per recording with RGB images named by
timestamp, ``depth/`` with the same names (uint16 mm), ``params.yaml`` (``intrinsics`` 3x3,
``extrinsics`` 4x4 = camera in the robot frame), ``odometry.csv`` or ``poseDict.csv`` (wheel) and
``rgbd_odom.csv`` (the authors' refined odometry, kept as a pose source of its own). CSV rows are
``ts, tx, ty, tz, qx, qy, qz, qw`` with ``ts`` the image file stem.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, cast

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from scipy.spatial.transform import Rotation

from data_schema.geometry import interpolate_poses, make_pose
from data_schema.raw import RawAttrs
from data_schema.spec import UNLABELED
from data_schema.store import DEFAULT_SHARD_FRAMES, StoreWriter
from stages.extract.config import ExtractConfig
from stages.extract.decode import depth_to_mm, imdecode_checked
from stages.extract.errors import ExtractError
from stages.extract.index import check_intrinsics
from stages.extract.recording import RecordingSummary
from stages.extract.tf import unit_quaternion

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
WHEEL_CSVS = ("odometry.csv", "poseDict.csv")
RGBD_CSV = "rgbd_odom.csv"


def is_published_dataset(path: Path) -> bool:
    return path.is_dir() and (path / f"{path.name}.json").exists() and (path / f"{path.name}.yaml").exists()


def recording_folders(root: Path) -> list[Path]:
    return sorted(p for p in root.iterdir() if p.is_dir() and (p / "params.yaml").exists() and (p / "depth").is_dir())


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


@dataclass
class CocoIndex:
    """Per image file name: its COCO id, and its polygons as (class id, [N,2] points)."""

    class_names: list[str]
    image_ids: dict[str, int]
    polygons: dict[str, list[tuple[int, list[NDArray[np.float64]]]]] = field(default_factory=dict)
    image_sets: dict[str, set[int]] = field(default_factory=dict)


#: Polygon coordinates beyond this (px) are corruption, not annotations (and would overflow int32 when drawn).
_MAX_COORDINATE = 1e6
_Coordinate = Annotated[float, Field(ge=-_MAX_COORDINATE, le=_MAX_COORDINATE, allow_inf_nan=False)]


class _Coco(BaseModel):
    """The COCO fields croptrail reads (others are ignored); checked before use, so a malformed file is named."""

    model_config = ConfigDict(extra="ignore")

    class Image(BaseModel):
        model_config = ConfigDict(extra="ignore")
        id: int
        file_name: str

    class Category(BaseModel):
        model_config = ConfigDict(extra="ignore")
        id: int
        name: str
        supercategory: str | None = None

    class Annotation(BaseModel):
        model_config = ConfigDict(extra="ignore")
        image_id: int
        category_id: int
        segmentation: list[list[_Coordinate]] | dict[str, Any] | None = None  # polygons, or RLE (crowd; unused)

    images: list[Image]
    annotations: list[Annotation]
    categories: list[Category]


def _first_problem(exc: ValidationError) -> str:
    error = exc.errors()[0]
    where = ".".join(str(part) for part in error["loc"]) or "the top level"
    more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    return f"{where}: {error['msg']}{more}"


def read_coco(root: Path, class_names: Sequence[str] | None) -> CocoIndex:
    """Classes are the categories' supercategories (SB20: crop/weed; BUP20: pepper), background first."""
    coco_path, sets_path = root / f"{root.name}.json", root / f"{root.name}.yaml"
    try:
        raw_coco = json.loads(coco_path.read_text())
        sets_raw: Any = yaml.safe_load(sets_path.read_text())
    except (OSError, ValueError, yaml.YAMLError) as exc:
        raise ExtractError(f"cannot read the annotations of {root}: {exc}") from None
    if not isinstance(raw_coco, dict):
        raise ExtractError(
            f"{coco_path} is not COCO json: its top level is a {type(raw_coco).__name__}, not an object."
        )
    for key in ("images", "annotations", "categories"):
        if key not in raw_coco:
            raise ExtractError(f"{coco_path} is not COCO json: it has no '{key}' list.")
    try:
        coco = _Coco.model_validate(raw_coco)
    except ValidationError as exc:
        raise ExtractError(f"{coco_path} is not COCO json croptrail can read: {_first_problem(exc)}.") from None
    categories = sorted(coco.categories, key=lambda c: c.id)
    supers = [c.supercategory or c.name for c in categories]
    names = list(class_names) if class_names else ["background", *dict.fromkeys(supers)]
    category_class: dict[int, int] = {}
    for category in coco.categories:
        name = category.supercategory or category.name
        if name not in names:
            raise ExtractError(
                f"{coco_path}: category {category.name!r} ({name!r}) is not in extract.class_names {names}."
            )
        category_class[category.id] = names.index(name)
    if len(names) > UNLABELED:
        raise ExtractError(f"{coco_path} has {len(names)} classes; label maps hold at most {UNLABELED} (uint8).")
    by_id = {img.id: img.file_name for img in coco.images}
    index = CocoIndex(class_names=names, image_ids={v: k for k, v in by_id.items()})
    for number, ann in enumerate(coco.annotations):
        file_name = by_id.get(ann.image_id)
        if file_name is None or not isinstance(ann.segmentation, list):
            continue  # RLE (crowd) regions are not used by BUP20/SB20
        if ann.category_id not in category_class:
            raise ExtractError(
                f"{coco_path}: annotation {number} has category_id {ann.category_id}, which no category has "
                f"(categories: {sorted(category_class)})."
            )
        odd = [len(ring) for ring in ann.segmentation if len(ring) % 2]
        if odd:
            raise ExtractError(
                f"{coco_path}: annotation {number} has a polygon of {odd[0]} coordinates; COCO polygons are x, y pairs."
            )
        rings = [np.asarray(ring, dtype=np.float64).reshape(-1, 2) for ring in ann.segmentation if len(ring) >= 6]
        index.polygons.setdefault(file_name, []).append((category_class[ann.category_id], rings))
    index.image_sets = _image_sets(sets_raw, sets_path)
    return index


def _image_sets(sets: Any, path: Path) -> dict[str, set[int]]:
    """``image_sets: {name: [COCO image ids]}`` (or the sets at the top level); entries that are not lists are
    other metadata and ignored."""
    if sets is None:
        return {}
    image_sets = sets.get("image_sets", sets) if isinstance(sets, dict) else None
    if not isinstance(image_sets, dict):
        raise ExtractError(
            f"{path} should map image set names to lists of COCO image ids; it holds {type(sets).__name__}."
        )
    out: dict[str, set[int]] = {}
    for name, ids in image_sets.items():
        if not isinstance(ids, list):
            continue
        bad = [i for i in ids if isinstance(i, bool) or not isinstance(i, int)]
        if bad:
            raise ExtractError(
                f"{path}: image set {name!r} holds {bad[0]!r}; image sets list COCO image ids (integers)."
            )
        out[str(name)] = set(ids)
    return out


@dataclass(frozen=True)
class LayoutJob:
    folder: str
    name: str
    config: ExtractConfig
    store_path: str
    class_names: list[str]
    image_ids: dict[str, int]
    polygons: dict[str, list[tuple[int, list[NDArray[np.float64]]]]]
    image_sets: dict[str, list[int]]


def layout_jobs(root: Path, config: ExtractConfig, store_path: str) -> tuple[list[LayoutJob], list[str]]:
    coco = read_coco(root, config.class_names)
    folders = recording_folders(root)
    if not folders:
        raise ExtractError(
            f"{root} looks like a published data set but holds no recording folder (with params.yaml and depth/)."
        )
    jobs = []
    for folder in folders:

        def local(name: str, folder: Path = folder) -> str | None:
            for candidate in (name, f"{folder.name}/{name}"):
                if candidate in coco.image_ids or candidate in coco.polygons:
                    return candidate
            return None

        images = _images(folder)
        keys = {p.name: local(p.name) for p in images}
        jobs.append(
            LayoutJob(
                folder=str(folder),
                name=f"{root.name}_{folder.name}",
                config=config,
                store_path=store_path,
                class_names=coco.class_names,
                image_ids={n: coco.image_ids[k] for n, k in keys.items() if k in coco.image_ids},
                polygons={n: coco.polygons[k] for n, k in keys.items() if k and k in coco.polygons},
                image_sets={s: sorted(ids) for s, ids in coco.image_sets.items()},
            )
        )
    return jobs, coco.class_names


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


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


def read_recording_params(folder: Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(K, T_base_camera) from a recording folder's ``params.yaml`` (``intrinsics`` 3x3, ``extrinsics`` 4x4)."""
    path = folder / "params.yaml"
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
        raise ExtractError(f"{path}: {type(exc).__name__} {exc}. {fix}") from None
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
    folder, config = Path(job.folder), job.config
    K, T_base_camera = read_recording_params(folder)
    wheel_csv = next((folder / n for n in WHEEL_CSVS if (folder / n).exists()), None)
    if wheel_csv is None:
        raise ExtractError(f"{folder} has no wheel odometry ({' or '.join(WHEEL_CSVS)}).")
    images = _images(folder)
    if len(images) < 2:
        raise ExtractError(f"{folder} holds {len(images)} images; need at least 2.")
    stamps = np.array([stamp_from_stem(p.stem) for p in images], dtype=np.int64)
    order = np.argsort(stamps, kind="stable")
    images, stamps = [images[i] for i in order], stamps[order]
    same = np.flatnonzero(np.diff(stamps) == 0)
    if same.size:
        first, second = images[same[0]].name, images[same[0] + 1].name
        raise ExtractError(f"{folder}: images {first} and {second} have the same time stamp; rename or remove one.")
    wheel_stamps, wheel_poses = read_csv_poses(wheel_csv)
    wheel_at, inside = interpolate_poses(wheel_stamps, wheel_poses, stamps, outside="drop")
    missing_depth = np.array([not (folder / "depth" / p.name).exists() for p in images])
    keep = inside & ~missing_depth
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
    writer = StoreWriter.attach(job.store_path, "raw")
    group = writer.group(job.name)
    first = _read_rgb(images[0])
    h, w = first.shape[:2]
    n = len(images)
    rgb = writer.create_array(group, "rgb", (n, h, w, 3))
    depth = writer.create_array(group, "depth", (n, h, w))
    label = writer.create_array(group, "label", (n, h, w), fill_value=UNLABELED)
    # an image listed in the COCO file without polygons is annotated as all background
    labeled = np.array([p.name in job.image_ids or p.name in job.polygons for p in images])
    for lo in range(0, n, DEFAULT_SHARD_FRAMES):
        batch = images[lo : lo + DEFAULT_SHARD_FRAMES]
        rgb[lo : lo + len(batch)] = np.stack([_read_rgb(p, (h, w)) for p in batch])
        depth[lo : lo + len(batch)] = np.stack([_read_depth(folder / "depth" / p.name, (h, w), config) for p in batch])
        if labeled[lo : lo + len(batch)].any():
            label[lo : lo + len(batch)] = np.stack(
                [
                    _rasterise(job.polygons.get(p.name, []), (h, w))
                    if labeled[lo + k]
                    else np.full((h, w), UNLABELED, np.uint8)
                    for k, p in enumerate(batch)
                ]
            )
    writer.write_array(group, "stamp_ns", stamps)
    writer.write_array(group, "labeled", labeled)
    writer.write_array(group, "wheel_pose", wheel_at)
    writer.write_array(group, "wheel/stamp_ns", wheel_stamps)
    writer.write_array(group, "wheel/pose", wheel_poses)
    if (folder / RGBD_CSV).exists():
        rgbd_stamps, rgbd_poses = read_csv_poses(folder / RGBD_CSV)
        writer.write_array(
            group, "rgbd_odom_pose", interpolate_poses(rgbd_stamps, rgbd_poses, stamps, outside="drop")[0]
        )
    frame_of_id = {job.image_ids[p.name]: f for f, p in enumerate(images) if p.name in job.image_ids}
    period = float(np.median(np.diff(stamps))) if n > 1 else 0.0
    summary = RecordingSummary(
        name=job.name,
        bag=str(folder),
        frames=n,
        labelled=int(labeled.sum()),
        colour_messages=len(order),
        dropped=dropped,
        colour_rate_hz=1e9 / period if period else 0.0,
        stamp_jitter_ms=float(np.std(np.diff(stamps)) / 1e6) if n > 2 else 0.0,
        odometry_coverage=float(inside.mean()),
        imu_samples=0,
        has_ground_truth=False,
        warnings=["published layout: no IMU stream"],
    )
    attrs = RawAttrs(
        K=K.tolist(),
        distortion=[0.0] * 5,
        image_size=[w, h],
        T_base_camera=T_base_camera.tolist(),
        records_T_base_imu=False,  # the published layout has no IMU
        class_names=job.class_names,
        frame_ids={"odom": "odom", "base": "base_link", "camera": "camera"},
        topics={"color": folder.name, "depth": "depth/", "odom": wheel_csv.name},
        image_sets={s: sorted(frame_of_id[i] for i in ids if i in frame_of_id) for s, ids in job.image_sets.items()},
        depth_units="mm",
        source={"folder": str(folder)},
        summary=summary.stored(),
    )
    writer.group(job.name, attrs=attrs)
    return summary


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
            "depth must be aligned to color."
        )
    return depth_to_mm(depth, "16UC1", config.depth_scale)


def _rasterise(polygons: list[tuple[int, list[NDArray[np.float64]]]], size: tuple[int, int]) -> NDArray[np.uint8]:
    """Background 0, then instances painted in annotation order (later ones on top, as COCO viewers do)."""
    mask = np.zeros(size, dtype=np.uint8)
    for class_id, rings in polygons:
        cv2.fillPoly(mask, [np.round(r).astype(np.int32) for r in rings], int(class_id))
    return mask


def describe_inputs(inputs: Sequence[str]) -> tuple[list[Path], list[Path]]:
    """Split the inputs into published data set roots and everything else (bags)."""
    roots: list[Path] = []
    rest: list[Path] = []
    for item in inputs:
        path = Path(item)
        (roots if is_published_dataset(path) else rest).append(path)
    return roots, rest
