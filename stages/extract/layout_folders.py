"""Where the recordings of a published data set (BUP20 / SB20) sit on disk, and which COCO image is which file.

The authors' loaders (reference-notes.md, "Published data layout") read two nestings:

- BUP20: one folder per recording with the images, ``depth/``, ``params.yaml``, ``odometry.csv`` and
  ``rgbd_odom.csv`` side by side;
- SB20: ``<recording>/<session>/rgb/<stamp>.png`` with ``params.yaml`` beside the images (in ``rgb/``) and
  ``depth/``, ``poseDict.csv``, ``rgbd_odom.csv`` and ``robot_mask.png`` one level up (the session folder).

Rather than hard-coding either, every folder of the data set (any depth) that holds time-stamped images is a
candidate recording; it is one when it has its depth frames and calibration, each in the folder itself or its
parent. A candidate that lacks either is reported by name, with what is missing, instead of being skipped
silently. COCO images are matched to files by their ``path`` (a path on the authors' machine: the part after
the data set's name is relative to the root) or ``file_name``; a reference that would leave the root is refused
before anything is read.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from stages.extract.errors import ExtractError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
WHEEL_CSVS = ("odometry.csv", "poseDict.csv")
RGBD_CSV = "rgbd_odom.csv"
PARAMS = "params.yaml"
ROBOT_MASK = "robot_mask.png"
DEPTH = "depth"
#: image stems that are time stamps (float seconds or integer s/ms/us/ns), as the published images are named
_STAMP_STEM = re.compile(r"[0-9]+(\.[0-9]+)?")


@dataclass(frozen=True)
class RecordingFolder:
    """One recording: its image folder and where its depth, calibration, odometry and robot mask are."""

    images: Path
    depth: Path
    params: Path
    wheel_csv: Path | None
    rgbd_csv: Path | None
    robot_mask: Path | None
    #: the image folder relative to the data set's root, e.g. ``2020_05_15_r11/2020_05_15_11_22_33/rgb``
    relative: PurePosixPath

    def image_files(self) -> list[Path]:
        return image_files(self.images)


@dataclass(frozen=True)
class IncompleteFolder:
    folder: Path
    missing: list[str]

    def describe(self, root: Path) -> str:
        return f"{self.folder.relative_to(root)} (no {' and no '.join(self.missing)})"


def image_files(folder: Path) -> list[Path]:
    """The time-stamped image files of a folder, sorted by name (the robot mask is not a frame)."""
    return sorted(
        p
        for p in folder.iterdir()
        if p.suffix.lower() in IMAGE_SUFFIXES and p.name != ROBOT_MASK and _STAMP_STEM.fullmatch(p.stem) and p.is_file()
    )


def _beside_or_above(folder: Path, name: str, *, directory: bool = False) -> Path | None:
    for where in (folder, folder.parent):
        candidate = where / name
        if candidate.is_dir() if directory else candidate.is_file():
            return candidate
    return None


def find_recordings(root: Path) -> tuple[list[RecordingFolder], list[IncompleteFolder]]:
    """Every image folder under ``root`` (symlinked folders are not followed): complete ones, and the others with
    what they lack. A recording's depth frames must carry its images' names (checked per frame on import)."""
    complete: list[RecordingFolder] = []
    incomplete: list[IncompleteFolder] = []
    for dirpath, dirnames, _ in os.walk(root):
        dirnames.sort()
        folder = Path(dirpath)
        if folder.name == DEPTH or folder == root:
            continue
        images = image_files(folder)
        if not images:
            continue
        depth = _beside_or_above(folder, DEPTH, directory=True)
        if depth is not None and not any((depth / p.name).exists() for p in images):
            depth = None  # a depth/ folder of another recording (the parent's), not this one's
        params = _beside_or_above(folder, PARAMS)
        missing = [
            what
            for what, have in ((f"{DEPTH}/ with the images' names beside or above it", depth), (PARAMS, params))
            if have is None
        ]
        if depth is None or params is None:
            incomplete.append(IncompleteFolder(folder, missing))
            continue
        wheel = next((p for n in WHEEL_CSVS if (p := _beside_or_above(folder, n)) is not None), None)
        complete.append(
            RecordingFolder(
                images=folder,
                depth=depth,
                params=params,
                wheel_csv=wheel,
                rgbd_csv=_beside_or_above(folder, RGBD_CSV),
                robot_mask=_beside_or_above(folder, ROBOT_MASK),
                relative=PurePosixPath(folder.relative_to(root).as_posix()),
            )
        )
    return complete, incomplete


def recording_name(root: Path, folder: RecordingFolder) -> str:
    """``<data set>_<path relative to the root, '/' -> '_'>``: BUP20_row01, SB20_2020_05_15_r11_..._rgb."""
    return "_".join([root.name, *folder.relative.parts])


# ------------------------------------------------------------------------------------------- COCO matching


def _parts(text: str) -> list[str]:
    return text.replace("\\", "/").split("/")


def coco_candidates(root: Path, file_name: str, path: str | None, where: str) -> list[PurePosixPath]:
    """Root-relative paths a COCO image may name, most specific first; a reference leaving the root is refused.

    ``path`` is the image's path on the authors' machine: what follows the data set's name (the root's folder
    name) is relative to the root; without that name any trailing part of it may be. ``file_name`` is relative to
    the root or to the image's recording folder."""
    refuse = (
        f"{where} points outside the data set's root {root} ({{what}}); croptrail reads only files inside it. Fix "
        "the COCO entry (paths are relative to the root after the data set's name)."
    )
    out: list[PurePosixPath] = []
    if path:
        parts = _parts(path)
        if ".." in parts:
            raise ExtractError(refuse.format(what=f"path {path!r} holds '..'"))
        if root.name in parts:
            rest = parts[len(parts) - 1 - parts[::-1].index(root.name) + 1 :]
            if rest and rest[0] == "" and any(rest):
                raise ExtractError(refuse.format(what=f"path {path!r} is absolute after {root.name!r}"))
            rest = [p for p in rest if p not in ("", ".")]
            if rest:
                out.append(PurePosixPath(*rest))
        else:
            kept = [p for p in parts if p not in ("", ".")]
            out.extend(PurePosixPath(*kept[k:]) for k in range(len(kept)))
    parts = _parts(file_name)
    if ".." in parts or file_name.startswith(("/", "\\")) or re.match(r"[A-Za-z]:[\\/]", file_name):
        raise ExtractError(refuse.format(what=f"file_name {file_name!r}"))
    kept = [p for p in parts if p not in ("", ".")]
    if kept:
        out.append(PurePosixPath(*kept))
    return list(dict.fromkeys(out))


def inside_root(root: Path, file: Path, where: str) -> None:
    """A file found through the data set must stay inside it once symlinks are resolved; else it is never read."""
    if not file.resolve().is_relative_to(root.resolve()):
        raise ExtractError(
            f"{where}: {file} is a symlink to {file.resolve()}, outside the data set's root {root}; croptrail reads "
            "only files inside it. Copy the file into the data set, or remove the entry."
        )


def first_three(items: Iterable[str]) -> str:
    items = list(items)
    return ", ".join(items[:3]) + (f" and {len(items) - 3} more" if len(items) > 3 else "")
