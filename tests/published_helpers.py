"""The published SB20 and BUP20 data sets in miniature, laid out as the authors' loaders read them.

reference-notes.md, "Published data layout": SB20 nests ``<recording>/<session>/rgb/<stamp>.png`` with
``params.yaml`` beside the images and ``depth/``, ``poseDict.csv``, ``rgbd_odom.csv`` and ``robot_mask.png``
in the session folder; BUP20 keeps images, ``depth/``, ``params.yaml``, ``odometry.csv`` and ``rgbd_odom.csv``
in one folder per recording. COCO images carry the authors' machine path; the SB20 yaml has the real subset's
quirks (``valid: [null]``, non-contiguous class ids, an ``unknown`` super category, the misspelt
``instace_nums``). Images are small synthetic textures that move with the camera (so that refine and register
have something to work on), 64x48 with 19-digit nanosecond stems.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

W, H = 64, 48
K = [[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]]
#: camera looking down from 0.9 m, x of the image along the robot's -y
E = [[0.0, -1.0, 0.0, 0.3], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.9], [0.0, 0.0, 0.0, 1.0]]
FRAMES = 10
LABELLED = (4, 9)
STEP_M = 0.01
PERIOD_NS = 100_000_000
#: the robot mask's corner (rows, columns), in the first SB20 session only
ROBOT = (slice(40, 48), slice(56, 64))
SB20_WEIGHTS = [1.4223, 18.0992, 46.3280, 9.6529]  # super categories bg, crop, unknown, weed (the real yaml)
BUP20_WEIGHTS = [1.4223, 8.1930]
AUTHORS_MACHINE = "/home/authors/datasets"


@dataclass
class Published:
    """A built data set: its root, recordings' image folders (root-relative), and the COCO ids per split."""

    root: Path
    folders: list[str]
    image_ids: dict[str, list[int]] = field(default_factory=dict)
    #: COCO image id -> (image folder, file name)
    images: dict[int, tuple[str, str]] = field(default_factory=dict)


def _texture(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (H // 4, 4 * W // 4, 3), dtype=np.uint8)
    return cv2.resize(small, (4 * W, H), interpolation=cv2.INTER_CUBIC)


def _csv(path: Path, stamps: list[int], step: float, skip: tuple[int, ...] = ()) -> None:
    lines = ["ts, tx, ty, tz, qx, qy, qz, qw"]
    lines += [f"{s}, {k * step:.6f}, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0" for k, s in enumerate(stamps) if k not in skip]
    path.write_text("\n".join(lines) + "\n")


def _recording(
    images: Path, session: Path, stamps: list[int], seed: int, *, wheel: str, skip_wheel: tuple[int, ...] = ()
) -> None:
    """Frames of a camera moving STEP_M per frame over a textured plane; CSVs and depth/ in ``session``."""
    (session / "depth").mkdir(parents=True, exist_ok=True)
    images.mkdir(parents=True, exist_ok=True)
    texture = _texture(seed)
    pixels_per_step = STEP_M * K[0][0] / 0.9
    for k, stamp in enumerate(stamps):
        x0 = int(round(k * pixels_per_step))
        rgb = np.ascontiguousarray(texture[:, x0 : x0 + W])
        cv2.imwrite(str(images / f"{stamp}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(session / "depth" / f"{stamp}.png"), np.full((H, W), 900, np.uint16))
    (images / "params.yaml").write_text(yaml.safe_dump({"intrinsics": K, "extrinsics": E}))
    _csv(session / wheel, stamps, STEP_M * 1.05, skip_wheel)
    _csv(session / "rgbd_odom.csv", stamps, STEP_M)


def _square(x: int, y: int, s: int) -> list[float]:
    return [x, y, x + s, y, x + s, y + s, x, y + s]


def _coco_dict(categories: list[dict[str, object]]) -> dict[str, list[dict[str, object]]]:
    return {"images": [], "annotations": [], "categories": categories}


def _add_image(
    coco: dict[str, list[dict[str, object]]], out: Published, name: str, folder: str, stamp: int, image_id: int
) -> None:
    """A COCO image as the authors' file has it: its path on their machine, and the bare file name."""
    file_name = f"{stamp}.png"
    coco["images"].append(
        {"id": image_id, "file_name": file_name, "path": f"{AUTHORS_MACHINE}/{name}/{folder}/{file_name}"}
    )
    out.images[image_id] = (folder, file_name)


def build_sb20(base: Path, name: str = "SB20") -> Published:
    """Two recordings of two sessions each (four recordings for croptrail), labelled frames 4 and 9 of each."""
    root = base / name
    out = Published(root, [])
    coco = _coco_dict(
        [
            {"id": 1, "name": "SB", "supercategory": "crop"},
            {"id": 3, "name": "Ch", "supercategory": "weed"},
            {"id": 5, "name": "Th", "supercategory": "weed"},
            {"id": 9, "name": "unknown", "supercategory": "unknown"},
            {"id": 20, "name": "An", "supercategory": "weed"},
        ]
    )
    t0 = 1_589_534_554_022_054_213
    image_id, annotation = 100, 1
    sessions = [("2020_05_15_r11", "2020_05_15_11_22_33"), ("2020_05_15_r11", "2020_05_15_11_40_02")]
    sessions += [("2020_05_20_r12", "2020_05_20_09_01_10"), ("2020_05_20_r12", "2020_05_20_09_30_45")]
    for n, (recording, session_name) in enumerate(sessions):
        session = root / recording / session_name
        stamps = [t0 + n * 10**12 + k * PERIOD_NS + 17 * k for k in range(FRAMES)]
        _recording(session / "rgb", session, stamps, seed=n, wheel="poseDict.csv", skip_wheel=(2,) if n == 1 else ())
        if n == 0:
            mask = np.zeros((H, W), np.uint8)
            mask[ROBOT] = 255
            cv2.imwrite(str(session / "robot_mask.png"), mask)
        folder = f"{recording}/{session_name}/rgb"
        out.folders.append(folder)
        for k in LABELLED:
            _add_image(coco, out, name, folder, stamps[k], image_id)
            for category, polygon in ((1, _square(8, 8, 16)), (3, [40, 4, 60, 4, 50, 20]), (9, _square(30, 30, 8))):
                coco["annotations"].append(
                    {"id": annotation, "image_id": image_id, "category_id": category, "segmentation": [polygon]}
                )
                annotation += 1
            image_id += 1
    ids = sorted(out.images)
    out.image_ids = {"train": ids[:4], "eval": ids[4:], "valid": []}
    root.mkdir(parents=True, exist_ok=True)
    (root / f"{name}.json").write_text(json.dumps(coco))
    sets = {
        "class_areas": [0.93, 0.02, 0.01, 0.01, 0.0, 0.0, 0.01, 0.0, 0.0],
        "class_ids": [0, 1, 3, 5, 6, 7, 9, 10, 20],
        "class_instances": [0, 40, 20, 5, 1, 1, 9, 1, 2],
        "class_labels": ["bg", "SB", "Ch", "Th", "Bi", "Pe", "unknown", "Chy", "An"],
        "class_num": 9,
        "class_weights": [1.4, 18.1, 30.0, 40.0, 50.0, 50.0, 46.3, 50.0, 45.0],
        "idf": [0.1, 2.0, 3.0, 4.0, 5.0, 5.0, 4.5, 5.0, 4.8],
        "image_sets": {"eval": out.image_ids["eval"], "train": out.image_ids["train"], "valid": [None]},
        "img_mu": [0.47, 0.46, 0.46],
        "img_std": [0.2, 0.2, 0.21],
        "img_size": {"height": H, "width": W},
        "super_categories": {
            "names": ["bg", "crop", "unknown", "weed"],
            "weights": SB20_WEIGHTS,
            "areas": [0.93, 0.02, 0.01, 0.03],
            "instace_nums": [0, 40, 9, 29],
        },
    }
    (root / f"{name}.yaml").write_text(yaml.safe_dump(sets, sort_keys=True))
    return out


def build_bup20(base: Path, name: str = "BUP20") -> Published:
    """Three recording folders, flat; one category of sweet pepper, labelled frames 4 and 9 of each."""
    root = base / name
    out = Published(root, [])
    coco = _coco_dict([{"id": 1, "name": "sweet_pepper", "supercategory": "pepper"}])
    t0 = 1_587_473_227_000_000_000
    image_id = 1
    for n, folder in enumerate(("CKA_row_1", "CKA_row_2", "CKA_row_3")):
        stamps = [t0 + n * 10**12 + k * PERIOD_NS for k in range(FRAMES)]
        _recording(root / folder, root / folder, stamps, seed=10 + n, wheel="odometry.csv")
        out.folders.append(folder)
        for k in LABELLED:
            _add_image(coco, out, name, folder, stamps[k], image_id)
            coco["annotations"].append(
                {"id": image_id, "image_id": image_id, "category_id": 1, "segmentation": [_square(20, 12, 12)]}
            )
            image_id += 1
    ids = sorted(out.images)
    out.image_ids = {"train": ids[:2], "valid": ids[2:4], "eval": ids[4:]}
    (root / f"{name}.json").write_text(json.dumps(coco))
    sets = {
        "image_sets": out.image_ids,
        "super_categories": {"names": ["bg", "pepper"], "weights": BUP20_WEIGHTS},
    }
    (root / f"{name}.yaml").write_text(yaml.safe_dump(sets))
    return out
