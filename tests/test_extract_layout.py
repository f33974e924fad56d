"""Import of the published BUP20/SB20 folder layout (COCO json + image sets + CSV odometry)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from data_schema import open_store
from stages.extract import ExtractConfig, ExtractError
from stages.extract import run as extract
from stages.extract.layout import stamp_from_stem

STAMPS = ["1587473227.000000", "1587473227.066667", "1587473227.133333", "1587473227.200000"]
K = [[100.0, 0.0, 31.5], [0.0, 100.0, 23.5], [0.0, 0.0, 1.0]]
E = [[0.0, -1.0, 0.0, 0.3], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.9], [0.0, 0.0, 0.0, 1.0]]


def _csv(path: Path, stamps: list[str], step: float) -> None:
    lines = ["ts, tx, ty, tz, qx, qy, qz, qw"]
    lines += [f"{s}, {k * step:.6f}, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0" for k, s in enumerate(stamps)]
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture()
def sb20(tmp_path: Path) -> tuple[Path, dict[str, np.ndarray]]:
    root = tmp_path / "SB20"
    rec = root / "row01"
    (rec / "depth").mkdir(parents=True)
    rng = np.random.default_rng(0)
    images = {}
    for stem in STAMPS:
        rgb = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        depth = rng.integers(500, 1500, (48, 64), dtype=np.uint16)
        cv2.imwrite(str(rec / f"{stem}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(rec / "depth" / f"{stem}.png"), depth)
        images[stem] = (rgb, depth)
    (rec / "params.yaml").write_text(yaml.safe_dump({"intrinsics": K, "extrinsics": E}))
    _csv(rec / "odometry.csv", ["1587473226.9", *STAMPS, "1587473227.3"], 0.026)
    _csv(rec / "rgbd_odom.csv", STAMPS, 0.025)
    coco = {
        "images": [{"id": 11, "file_name": f"{STAMPS[1]}.png"}, {"id": 12, "file_name": f"row01/{STAMPS[3]}.png"}],
        "categories": [
            {"id": 1, "name": "beta_vulgaris", "supercategory": "crop"},
            {"id": 2, "name": "chenopodium", "supercategory": "weed"},
        ],
        "annotations": [
            {"id": 1, "image_id": 11, "category_id": 1, "segmentation": [[10, 10, 30, 10, 30, 30, 10, 30]]},
            {"id": 2, "image_id": 12, "category_id": 2, "segmentation": [[40, 5, 60, 5, 50, 25]]},
        ],
    }
    (root / "SB20.json").write_text(json.dumps(coco))
    (root / "SB20.yaml").write_text(yaml.safe_dump({"image_sets": {"train": [11], "valid": [], "eval": [12]}}))
    return root, images


def test_published_layout_imports_into_raw(sb20, tmp_path: Path) -> None:
    root, images = sb20
    out = tmp_path / "raw.zarr"
    [summary] = extract(ExtractConfig(inputs=[str(root)], out=str(out)))
    assert summary.frames == 4 and summary.labelled == 2
    store = open_store(out, "raw")
    group = store.group("SB20_row01")
    assert group.attrs["class_names"] == ["background", "crop", "weed"]
    np.testing.assert_array_equal(group["stamp_ns"][:], [stamp_from_stem(s) for s in STAMPS])
    for f, stem in enumerate(STAMPS):
        np.testing.assert_array_equal(group["rgb"][f], images[stem][0])
        np.testing.assert_array_equal(group["depth"][f], images[stem][1])
    assert group["labeled"][:].tolist() == [False, True, False, True]
    label = group["label"][:]
    assert (label[0] == 255).all() and (label[2] == 255).all()
    assert label[1, 20, 20] == 1 and label[1, 40, 50] == 0  # crop square, background elsewhere
    assert label[3, 10, 50] == 2 and label[3, 40, 10] == 0  # weed triangle
    np.testing.assert_allclose(group["wheel_pose"][:, 0, 3], 0.026 * np.arange(1, 5), atol=1e-9)
    np.testing.assert_allclose(group["rgbd_odom_pose"][:, 0, 3], 0.025 * np.arange(4), atol=1e-9)
    np.testing.assert_allclose(group.attrs["K"], K)
    np.testing.assert_allclose(group.attrs["T_base_camera"], E)
    assert group.attrs["image_sets"] == {"train": [1], "valid": [], "eval": [3]}


def test_stamps_from_file_stems() -> None:
    assert stamp_from_stem("1587473227.5") == 1_587_473_227_500_000_000
    assert stamp_from_stem("1587473227") == 1_587_473_227_000_000_000
    assert stamp_from_stem("1587473227123") == 1_587_473_227_123_000_000
    assert stamp_from_stem("1587473227123456789") == 1_587_473_227_123_456_789
    with pytest.raises(ExtractError, match="not a timestamp"):
        stamp_from_stem("frame_0001")


def test_missing_params_yaml_keys_and_bad_depth_are_clear_errors(sb20, tmp_path: Path) -> None:
    root, _ = sb20
    (root / "row01" / "params.yaml").write_text(yaml.safe_dump({"intrinsics": K}))
    out = tmp_path / "raw.zarr"
    with pytest.raises(ExtractError, match="extrinsics"):
        extract(ExtractConfig(inputs=[str(root)], out=str(out)))
    assert not out.exists() and not list(tmp_path.glob(".raw.zarr.tmp-*"))
    (root / "row01" / "params.yaml").write_text(yaml.safe_dump({"intrinsics": K, "extrinsics": E}))
    cv2.imwrite(str(root / "row01" / "depth" / f"{STAMPS[2]}.png"), np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(ExtractError, match="uint16 depth"):
        extract(ExtractConfig(inputs=[str(root)], out=str(out)))
    assert not out.exists()
