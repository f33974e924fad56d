"""SB20 and BUP20 as downloaded: the authors' nesting, the real yaml's quirks, the paper's classes,
every bad input a clear error with nothing written, and the whole chain extract -> evaluate on them."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from published_helpers import BUP20_WEIGHTS, LABELLED, ROBOT, SB20_WEIGHTS, H, W, build_bup20, build_sb20

from data_schema import open_store
from stages.extract import ExtractConfig, ExtractError
from stages.extract import run as extract

SB20_NAMES = [
    "SB20_2020_05_15_r11_2020_05_15_11_22_33_rgb",
    "SB20_2020_05_15_r11_2020_05_15_11_40_02_rgb",
    "SB20_2020_05_20_r12_2020_05_20_09_01_10_rgb",
    "SB20_2020_05_20_r12_2020_05_20_09_30_45_rgb",
]
#: the fixture's polygons: crop square at (8..24, 8..24), weed triangle, unknown square at (30..38, 30..38)
CROP, UNKNOWN = (16, 16), (34, 34)


def _run(root: Path, out: Path, **kwargs: object):
    return extract(ExtractConfig.model_validate({"inputs": [str(root)], "out": str(out), **kwargs}))


def _nothing_written(out: Path) -> None:
    assert not out.exists() and not list(out.parent.glob(f".{out.name}.tmp-*"))


def test_sb20_as_downloaded_gives_the_papers_three_classes_with_unknown_ignored(tmp_path: Path) -> None:
    sb20 = build_sb20(tmp_path / "data")
    out = tmp_path / "raw.zarr"
    summaries = _run(sb20.root, out, preset="field")
    assert [s.name for s in summaries] == SB20_NAMES
    assert [(s.frames, s.labelled) for s in summaries] == [(10, 2)] * 4
    store = open_store(out, "raw")
    first = store.group(SB20_NAMES[0])
    attrs = dict(first.attrs)
    assert attrs["class_names"] == ["background", "crop", "weed"]
    label = first["label"][:]
    for f in LABELLED:
        assert label[f][CROP] == 1 and label[f][10, 50] == 2 and label[f][UNKNOWN] == 255 and label[f][2, 2] == 0
        assert (label[f][ROBOT] == 255).all()  # the robot mask's pixels are ignore
    assert (label[0] == 255).all()  # unlabelled frames stay not annotated
    np.testing.assert_array_equal(first["robot_mask"][:], np.pad(np.ones((8, 8), bool), ((40, 0), (56, 0))))
    assert "robot_mask" not in store.group(SB20_NAMES[1])
    # the yaml's statistics as the authors' values, their weights mapped onto the three classes
    published = attrs["published"]
    assert published["weights"] == [SB20_WEIGHTS[0], SB20_WEIGHTS[1], SB20_WEIGHTS[3]]
    assert published["img_mu"] == [0.47, 0.46, 0.46] and published["img_std"] == [0.2, 0.2, 0.21]
    assert published["class_ids"] == [0, 1, 3, 5, 6, 7, 9, 10, 20]
    # valid: [null] is an empty set; the COCO ids became frame indices of this recording
    assert attrs["image_sets"] == {"train": list(LABELLED), "eval": [], "valid": []}
    assert dict(store.group(SB20_NAMES[3]).attrs)["image_sets"] == {"train": [], "eval": list(LABELLED), "valid": []}
    assert first["rgbd_odom_pose"].shape == (10, 4, 4) and np.isfinite(first["rgbd_odom_pose"][:]).all()
    notes = " | ".join(summaries[0].warnings)
    assert "81 pixels" not in notes and "162 pixels in 2 of 2 labelled images set to ignore (255)" in notes
    assert "robot_mask.png: 64 robot pixels per frame" in notes
    # a wheel CSV without the row of frame 2 is reported, the frame interpolated
    assert any("poseDict.csv: 1 of 10 frames have no row: 1 interpolated" in w for w in summaries[1].warnings)


def test_odometry_csvs_covering_part_of_the_images_are_reported(tmp_path: Path) -> None:
    sb20 = build_sb20(tmp_path / "data")
    session = sb20.root / "2020_05_15_r11" / "2020_05_15_11_22_33"
    for csv in ("poseDict.csv", "rgbd_odom.csv"):
        lines = (session / csv).read_text().splitlines()
        (session / csv).write_text("\n".join(lines[:-2]) + "\n")  # no rows for the last two frames
    [first, *_] = _run(sb20.root, tmp_path / "raw.zarr", preset="field")
    notes = " | ".join(first.warnings)
    assert "poseDict.csv: 2 of 10 frames have no row: 0 interpolated between rows, 2 outside the rows dropped" in notes
    assert first.frames == 8 and first.dropped == {"outside odometry coverage": 2}
    assert "rgbd_odom.csv: 2 of 8 frames have no row" not in notes  # the dropped frames are not asked for again


def test_the_folder_above_the_data_set_stands_for_it(tmp_path: Path) -> None:
    """The authors' loaders take the folder holding <NAME>/ as their root; croptrail takes either."""
    sb20 = build_sb20(tmp_path / "data")
    summaries = _run(sb20.root.parent, tmp_path / "raw.zarr", preset="field")
    assert [s.name for s in summaries] == SB20_NAMES


@pytest.mark.slow
def test_unknown_as_background_and_explicit_class_names_win(tmp_path: Path) -> None:
    sb20 = build_sb20(tmp_path / "data")
    [summary, *_] = _run(sb20.root, tmp_path / "a.zarr", preset="field", unknown="background")
    label = open_store(tmp_path / "a.zarr", "raw").group(SB20_NAMES[0])["label"][LABELLED[0]]
    assert label[UNKNOWN] == 0 and label[CROP] == 1
    assert any("162 pixels in 2 of 2 labelled images set to background" in w for w in summary.warnings)
    _run(sb20.root, tmp_path / "b.zarr", class_names=["background", "crop", "weed", "unknown"])
    group = open_store(tmp_path / "b.zarr", "raw").group(SB20_NAMES[0])
    assert group.attrs["class_names"] == ["background", "crop", "weed", "unknown"]
    assert group["label"][LABELLED[0]][UNKNOWN] == 3
    # without a preset: background + the super categories but unknown
    _run(sb20.root, tmp_path / "c.zarr")
    assert open_store(tmp_path / "c.zarr", "raw").group(SB20_NAMES[0]).attrs["class_names"] == [
        "background",
        "crop",
        "weed",
    ]


def test_bup20_as_downloaded_with_preset_glasshouse(tmp_path: Path) -> None:
    bup20 = build_bup20(tmp_path / "data")
    out = tmp_path / "raw.zarr"
    summaries = _run(bup20.root, out, preset="glasshouse")
    assert [s.name for s in summaries] == ["BUP20_CKA_row_1", "BUP20_CKA_row_2", "BUP20_CKA_row_3"]
    group = open_store(out, "raw").group("BUP20_CKA_row_2")
    assert group.attrs["class_names"] == ["background", "fruit"]
    assert group.attrs["published"]["weights"] == BUP20_WEIGHTS
    assert group["label"][LABELLED[0]][18, 26] == 1 and group["label"][LABELLED[0]][2, 2] == 0
    assert dict(group.attrs)["image_sets"] == {"train": [], "valid": list(LABELLED), "eval": []}


# ------------------------------------------------------------------------------------------- bad inputs


def _coco(root: Path) -> dict:
    return json.loads((root / f"{root.name}.json").read_text())


def _write_coco(root: Path, coco: dict) -> None:
    (root / f"{root.name}.json").write_text(json.dumps(coco))


def _sets(root: Path, edit) -> None:
    path = root / f"{root.name}.yaml"
    sets = yaml.safe_load(path.read_text())
    edit(sets)
    path.write_text(yaml.safe_dump(sets))


def _string_id(root: Path) -> None:
    _sets(root, lambda s: s["image_sets"]["train"].append("104"))


def _float_id(root: Path) -> None:
    _sets(root, lambda s: s["image_sets"]["eval"].append(104.0))


def _unmatched(root: Path) -> None:
    coco = _coco(root)
    for image in coco["images"][:4]:
        image["path"] = image["path"].replace("2020_05_15_r11", "2020_05_15_r99")
        image["file_name"] = "r99/" + image["file_name"]
    _write_coco(root, coco)


def _claimed_twice(root: Path) -> None:
    coco = _coco(root)
    image = coco["images"][0]
    del image["path"]
    other = root / "2020_05_15_r11" / "2020_05_15_11_40_02" / "rgb"
    shutil.copy(root / "2020_05_15_r11" / "2020_05_15_11_22_33" / "rgb" / image["file_name"], other)
    shutil.copy(root / "2020_05_15_r11" / "2020_05_15_11_22_33" / "depth" / image["file_name"], other.parent / "depth")
    _write_coco(root, coco)


def _dotdot(root: Path) -> None:
    coco = _coco(root)
    coco["images"][0]["path"] = "/home/authors/datasets/SB20/../../../etc/passwd"
    _write_coco(root, coco)


def _absolute_after_prefix(root: Path) -> None:
    coco = _coco(root)
    coco["images"][0]["path"] = "/home/authors/datasets/SB20//etc/passwd"
    _write_coco(root, coco)


def _file_name_out(root: Path) -> None:
    coco = _coco(root)
    del coco["images"][0]["path"]
    coco["images"][0]["file_name"] = "../SB20/2020_05_15_r11/x.png"
    _write_coco(root, coco)


def _symlink_out(root: Path) -> None:
    outside = root.parent / "elsewhere.png"
    cv2.imwrite(str(outside), np.zeros((H, W, 3), np.uint8))
    rgb = root / "2020_05_15_r11" / "2020_05_15_11_22_33" / "rgb"
    target = sorted(rgb.glob("*.png"))[LABELLED[0]]
    target.unlink()
    os.symlink(outside, target)


def _no_intrinsics(root: Path) -> None:
    path = root / "2020_05_20_r12" / "2020_05_20_09_01_10" / "rgb" / "params.yaml"
    params = yaml.safe_load(path.read_text())
    del params["intrinsics"]
    path.write_text(yaml.safe_dump(params))


def _depth_size(root: Path) -> None:
    depth = root / "2020_05_20_r12" / "2020_05_20_09_01_10" / "depth"
    cv2.imwrite(str(sorted(depth.glob("*.png"))[3]), np.full((H // 2, W // 2), 900, np.uint16))


def _no_depth(root: Path) -> None:
    shutil.rmtree(root / "2020_05_20_r12" / "2020_05_20_09_30_45" / "depth")


BAD = {
    "string id": (_string_id, r"SB20\.yaml: image set 'train' holds '104' \(str\)"),
    "float id": (_float_id, r"SB20\.yaml: image set 'eval' holds 104\.0 \(float\)"),
    "unmatched": (_unmatched, r"4 of 8 COCO images of .*SB20\.json match no image on disk.*r99.*--skip-incomplete"),
    "claimed twice": (_claimed_twice, r"SB20\.json: image 100 .* is claimed by 2 recordings"),
    "dot-dot": (_dotdot, r"SB20\.json: image 100 points outside the data set's root .*'\.\.'"),
    "absolute": (_absolute_after_prefix, r"SB20\.json: image 100 points outside .* is absolute after 'SB20'"),
    "file_name dot-dot": (_file_name_out, r"SB20\.json: image 100 points outside .*\(file_name '\.\./SB20"),
    "symlink": (_symlink_out, r"is a symlink to .*elsewhere\.png, outside the data set's root"),
    "no intrinsics": (_no_intrinsics, r"09_01_10/rgb/params\.yaml: has no 'intrinsics'.*params\.yaml needs"),
    "depth size": (_depth_size, r"depth/\d+\.png is 32x24 but its color image is 64x48.*Re-export"),
    "incomplete": (
        _no_depth,
        r"1 image folder\(s\) cannot be imported: 2020_05_20_r12/2020_05_20_09_30_45/rgb \(no depth/",
    ),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_published_inputs_are_clear_errors_and_write_nothing(tmp_path: Path, case: str) -> None:
    sb20 = build_sb20(tmp_path / "data")
    spoil, message = BAD[case]
    spoil(sb20.root)
    out = tmp_path / "raw.zarr"
    with pytest.raises(ExtractError, match=message) as caught:
        _run(sb20.root, out, preset="field")
    assert "\n" not in str(caught.value)
    _nothing_written(out)


def test_skip_incomplete_goes_on_without_them_and_says_so(tmp_path: Path) -> None:
    sb20 = build_sb20(tmp_path / "data")
    _unmatched(sb20.root)
    _no_depth(sb20.root)
    summaries = _run(sb20.root, tmp_path / "raw.zarr", preset="field", skip_incomplete=True)
    assert [s.name for s in summaries] == SB20_NAMES[:3]
    assert [s.labelled for s in summaries] == [0, 0, 2]  # the first two lost their COCO images
    notes = " | ".join(summaries[0].warnings)
    assert "skipped 1 incomplete image folder(s)" in notes and "2020_05_20_r12/2020_05_20_09_30_45/rgb" in notes
    # the skipped folder's two COCO images match no file either
    assert "6 of 8 COCO images" in notes and "imported without them" in notes


# ------------------------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_sb20_as_downloaded_end_to_end(tmp_path: Path) -> None:
    """extract --preset field -> refine -> sequences -> register (rgbd_odom and wheel) -> train (the yaml's
    weights) -> evaluate, at a tiny size."""
    from stages.evaluate import EvaluateConfig
    from stages.evaluate import run as evaluate
    from stages.refine import RefineConfig
    from stages.refine import run as refine
    from stages.register import RegisterConfig
    from stages.register import run as register
    from stages.sequences import SequencesConfig
    from stages.sequences import run as sequences
    from stages.train import TrainConfig
    from stages.train import run as train

    sb20 = build_sb20(tmp_path / "data")
    raw, poses, seq, reg = (tmp_path / f"{n}.zarr" for n in ("raw", "poses", "sequences", "registration"))
    _run(sb20.root, raw, preset="field")
    refine(RefineConfig.model_validate({"raw": str(raw), "out": str(poses), "kiss_icp": {"enabled": False}}))
    assert set(open_store(poses, "poses").group(SB20_NAMES[0])) >= {"wheel", "refined", "rgbd_odom"}
    sequences(
        SequencesConfig.model_validate(
            {
                "raw": str(raw),
                "out": str(seq),
                "spacings": {"random": {"delta_max": 3}},
                "splits": {"by": "recording", "counts": {"train": "rest", "val": 1, "eval": 1}},
            }
        )
    )
    register(
        RegisterConfig(raw=str(raw), poses=str(poses), sequences=str(seq), out=str(reg), sources=["wheel", "rgbd_odom"])
    )
    checkpoints = tmp_path / "checkpoints"
    experiments = ["st-atte-random-rgbd_odom", "st-atte-random-wheel"]
    for experiment in experiments:
        trained = train(
            TrainConfig.model_validate(
                {
                    "experiment": experiment,
                    "raw": str(raw),
                    "sequences": str(seq),
                    "registration": str(reg),
                    "out": str(checkpoints / experiment / "seed0"),
                    "size": [64, 48],
                    "width": 1 / 16,
                    "steps": 2,
                    "val_every_steps": 2,
                    "decay_steps": 2,
                    "batch_size": 2,
                    "threads": 1,
                    "class_weights": "published",
                }
            )
        )
        model = json.loads((Path(trained.out) / "model.json").read_text())
        assert model["class_weights"] == [SB20_WEIGHTS[0], SB20_WEIGHTS[1], SB20_WEIGHTS[3]]
    metrics = tmp_path / "metrics.json"
    evaluate(
        EvaluateConfig.model_validate(
            {
                "experiments": experiments,
                "odometry": "rgbd_odom",
                "raw": str(raw),
                "sequences": str(seq),
                "registration": str(reg),
                "checkpoints": str(checkpoints),
                "out": str(tmp_path / "report"),
                "metrics": str(metrics),
                "device": "cpu",
                "bootstrap": 10,
                "panels": 1,
            }
        )
    )
    table3 = json.loads(metrics.read_text())["table3"]["st-atte"]
    assert {"wheel", "rgbd_odom"} <= set(table3)


def test_bup20_is_a_named_train_size_with_bicubic_rgb() -> None:
    import torch

    from data_schema.dataset import resize_rgb
    from stages.train import TrainConfig

    bup20 = TrainConfig.model_validate({"size": "bup20"})
    assert (bup20.size, bup20.rgb_resize) == ((416, 704), "bicubic")
    assert TrainConfig.model_validate({"size": "sb20"}).size == (640, 480)
    assert TrainConfig.model_validate({"size": "bup20", "rgb_resize": "area"}).rgb_resize == "area"
    paper = (Path(__file__).parents[1] / "params-paper.yaml").read_text()
    assert "size: bup20" in paper
    images = torch.rand(2, 3, 96, 128)
    resized = resize_rgb(images, (64, 112), "bicubic")
    assert resized.shape == (2, 3, 112, 64) and float(resized.min()) >= 0.0 and float(resized.max()) <= 1.0
