"""The data contract applied to zarr v3: creation, layout, atomic writes, validation with clear errors."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import zarr
from conftest import (
    FIRST_GROUP,
    FRAMES,
    HEIGHT,
    PAIRS,
    SAMPLES,
    WIDTH,
    WRITERS,
    rewrite_array,
    set_root_meta,
    snapshot,
    write_poses,
    write_raw,
)

from data_schema import SCHEMA_VERSIONS, SPECS, StoreError, create_store, describe, open_store
from data_schema.spec import WRITER_STAGE
from data_schema.store import size_on_disk

KINDS = sorted(WRITERS)


# --------------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("kind", KINDS)
def test_each_kind_creates_opens_validates_and_describes(make_store, kind):
    path = make_store(kind)
    store = open_store(path, kind=kind)
    assert store.kind == kind
    assert store.version == SCHEMA_VERSIONS[kind]
    meta = store.provenance
    assert meta["schema"] == kind and meta["software"] and meta["created"]
    assert FIRST_GROUP[kind] in store.groups
    assert all(len(name.split("/")) == len(SPECS[kind].levels) for name in store.groups)

    summary = describe(store)
    assert summary["kind"] == kind and summary["version"] == SCHEMA_VERSIONS[kind]
    assert summary["levels"] == list(SPECS[kind].levels)
    assert summary["size_bytes"] == size_on_disk(str(path)) > 0
    group = summary["groups"][FIRST_GROUP[kind]]
    required = {a.path for a in SPECS[kind].arrays if a.required}
    assert required <= set(group["arrays"])
    for array_path, info in group["arrays"].items():
        spec = SPECS[kind].array(array_path)
        assert info["dims"] == list(spec.dims)
        assert info["dtype"] == spec.dtype
        assert info["units"] == spec.units


def test_provenance_and_root_attrs_are_recorded(make_store):
    raw = open_store(make_store("raw"))
    assert raw.provenance["inputs"] == ["synthetic.bag"]
    assert raw.provenance["config"] == {"fps": 15}
    seqs = open_store(make_store("sequences"))
    assert seqs.root.attrs["splits"] == ["train", "val", "test"]
    assert sorted(seqs.groups) == ["random", "regular"]
    assert seqs.groups["regular"].attrs["length"] == 3


def test_describe_counts_the_leading_dimension(make_store):
    assert describe(open_store(make_store("raw")))["groups"]["rec0"]["frames"] == FRAMES
    assert describe(open_store(make_store("registration")))["groups"]["wheel/regular"]["samples"] == SAMPLES


def test_raw_data_round_trips(tmp_path):
    path = write_raw(tmp_path / "raw.zarr")
    group = open_store(path, kind="raw").group("rec0")
    assert group["rgb"].shape == (FRAMES, HEIGHT, WIDTH, 3)
    np.testing.assert_array_equal(group["labeled"][:], [True, False, True, False, True])
    assert group["wheel_pose"][2, 0, 3] == pytest.approx(0.2)
    assert group.attrs["image_size"] == [WIDTH, HEIGHT]
    np.testing.assert_allclose(group.attrs["K"][0], [30.0, 0.0, 15.5])  # numpy attrs stored as JSON lists


def test_store_group_error_lists_existing_groups(raw_store):
    with pytest.raises(StoreError, match=r"no recording group 'nope'; it has: rec0"):
        open_store(raw_store).group("nope")


@pytest.mark.parametrize("kind", KINDS)
def test_every_array_has_dimension_names_and_units(make_store, kind):
    store = open_store(make_store(kind))
    for group in store.groups.values():
        for spec in SPECS[kind].arrays:
            if spec.path not in group:
                assert not spec.required
                continue
            array = group[spec.path]
            assert tuple(array.metadata.dimension_names) == spec.dims
            assert array.attrs.get("units") == spec.units
            assert np.dtype(array.dtype) == np.dtype(spec.dtype)


def test_image_arrays_are_chunked_per_frame_and_sharded(raw_store):
    group = open_store(raw_store).group("rec0")
    rgb = group["rgb"]
    assert rgb.chunks == (1, HEIGHT, WIDTH, 3)
    assert rgb.shards == (FRAMES, HEIGHT, WIDTH, 3)  # fewer frames than a shard holds: one shard
    assert group["depth"].chunks == (1, HEIGHT, WIDTH)
    assert group["depth"].shards == (FRAMES, HEIGHT, WIDTH)
    assert group["label"].chunks == (1, HEIGHT, WIDTH)
    # non-image arrays are one plain chunk
    assert group["wheel_pose"].shards is None
    assert group["wheel_pose"].chunks == (FRAMES, 4, 4)
    assert group["stamp_ns"].shards is None


def test_shards_hold_many_frames_per_file(tmp_path):
    path = write_raw(tmp_path / "raw.zarr", shard_frames=2)
    rgb = open_store(path).group("rec0")["rgb"]
    assert rgb.chunks == (1, HEIGHT, WIDTH, 3)
    assert rgb.shards == (2, HEIGHT, WIDTH, 3)
    chunk_files = [f for f in (path / "rec0" / "rgb").rglob("*") if f.is_file() and f.name != "zarr.json"]
    assert len(chunk_files) == 3  # ceil(5 / 2) shard files, not 5 chunk files
    rng = np.random.default_rng(0)  # same draw as the builder: the data survives the sharding
    np.testing.assert_array_equal(rgb[:], rng.integers(0, 256, (FRAMES, HEIGHT, WIDTH, 3), dtype=np.uint8))


def test_registration_layout(make_store):
    group = open_store(make_store("registration"), kind="registration").group("wheel/regular")
    assert group["shift"].shape == (SAMPLES, PAIRS, HEIGHT, WIDTH, 2)
    assert group["shift"].chunks == (1, 1, HEIGHT, WIDTH, 2)
    assert group["shift"].shards == (SAMPLES, PAIRS, HEIGHT, WIDTH, 2)
    assert group["target_depth"].chunks == (1, 1, HEIGHT, WIDTH)
    assert group.attrs["pose_source"] == "wheel"


def test_writer_rejects_bad_group_names_and_shapes(tmp_path):
    with (
        pytest.raises(
            StoreError, match=r"group name 'wheel' does not fit a registration store, whose groups are source/spacing"
        ),
        create_store(tmp_path / "r.zarr", "registration") as writer,
    ):
        writer.group("wheel")
    with (
        pytest.raises(StoreError, match=r"array 'rgb' needs 4 dims"),
        create_store(tmp_path / "x.zarr", "raw") as writer,
    ):
        writer.create_array(writer.group("rec0"), "rgb", (5, 24, 32))
    assert not any(tmp_path.iterdir())


# ------------------------------------------------------------------------------------------ atomicity


def test_exception_inside_create_store_leaves_nothing(tmp_path):
    dest = tmp_path / "out" / "raw.zarr"
    with pytest.raises(RuntimeError, match="killed halfway"), create_store(dest, "raw") as writer:
        group = writer.group("rec0")
        writer.write_array(group, "stamp_ns", np.arange(FRAMES))
        raise RuntimeError("killed halfway")
    assert not dest.exists()
    assert list(dest.parent.iterdir()) == []  # no temporary directory left behind


def test_incomplete_store_fails_validation_and_leaves_nothing(tmp_path):
    dest = tmp_path / "raw.zarr"
    with pytest.raises(StoreError, match=r"being written.*required attrs"), create_store(dest, "raw") as writer:
        writer.group("rec0")
    assert list(tmp_path.iterdir()) == []


def test_failed_rewrite_keeps_the_previous_store_unchanged(tmp_path):
    dest = write_raw(tmp_path / "raw.zarr")
    before = snapshot(dest)
    with pytest.raises(ValueError, match="bad frame"), create_store(dest, "raw") as writer:
        writer.write_array(writer.group("rec9"), "stamp_ns", np.arange(3))
        raise ValueError("bad frame")
    assert snapshot(dest) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw.zarr"]
    # a rewrite that fails validation is refused the same way
    with pytest.raises(StoreError), create_store(dest, "raw") as writer:
        writer.write_array(writer.group("rec0", attrs={"K": [1]}), "stamp_ns", np.arange(3))
    assert snapshot(dest) == before
    assert open_store(dest).groups.keys() == {"rec0"}


def test_successful_rewrite_replaces_the_store(tmp_path):
    dest = write_raw(tmp_path / "raw.zarr")
    write_raw(dest, recordings=("a", "b"), frames=3)
    store = open_store(dest)
    assert sorted(store.groups) == ["a", "b"]
    assert store.group("a")["rgb"].shape[0] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw.zarr"]  # no .old / .tmp leftovers


def test_non_croptrail_directory_is_refused(tmp_path):
    precious = tmp_path / "photos"
    precious.mkdir()
    (precious / "holiday.jpg").write_bytes(b"\xff\xd8 not really")
    with (
        pytest.raises(
            StoreError, match=r"refusing to write a raw store to .*photos: the path exists and is not a croptrail store"
        ),
        create_store(precious, "raw"),
    ):
        pytest.fail("the body must not run")
    assert (precious / "holiday.jpg").read_bytes() == b"\xff\xd8 not really"
    plain = tmp_path / "plain.zarr"
    zarr.open_group(str(plain), mode="w").attrs["owner"] = "someone else"
    with pytest.raises(StoreError, match="is not a croptrail store"), create_store(plain, "raw"):
        pass
    assert zarr.open_group(str(plain), mode="r").attrs["owner"] == "someone else"


def test_store_of_another_kind_is_not_overwritten(tmp_path):
    dest = write_poses(tmp_path / "poses.zarr")
    before = snapshot(dest)
    with pytest.raises(StoreError, match=r"holds a croptrail 'poses' store"), create_store(dest, "raw"):
        pass
    assert snapshot(dest) == before


# --------------------------------------------------------------------------------- validation errors


def test_plain_folder_is_not_a_store(tmp_path):
    (tmp_path / "folder").mkdir()
    with pytest.raises(StoreError, match=r"folder is not a zarr v3 store .*point at one of those"):
        open_store(tmp_path / "folder")


def test_plain_file_is_not_a_store(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_text("hello")
    with pytest.raises(StoreError, match=r"notes.txt is not a zarr v3 store"):
        open_store(path)


def test_missing_path(tmp_path):
    with pytest.raises(StoreError, match=r"no store at .*nothing.zarr: the path does not exist. Check the path."):
        open_store(tmp_path / "nothing.zarr")
    with pytest.raises(StoreError, match=r"Run `croptrail refine` to create it"):
        open_store(tmp_path / "nothing.zarr", kind="poses")


def test_plain_zarr_group_is_not_croptrail(tmp_path):
    zarr.open_group(str(tmp_path / "plain.zarr"), mode="w", zarr_format=3)
    with pytest.raises(
        StoreError, match=r"plain.zarr is a zarr store but not a croptrail store: its root has no 'croptrail'"
    ):
        open_store(tmp_path / "plain.zarr")


def test_store_of_another_kind(make_store):
    path = make_store("poses")
    with pytest.raises(StoreError) as info:
        open_store(path, kind="raw")
    message = str(info.value)
    assert "is a croptrail 'poses' store, but a 'raw' store is needed here" in message
    assert "croptrail extract" in message


def test_unknown_kind_asked_for(raw_store):
    with pytest.raises(KeyError, match="unknown store kind 'rawr'"):
        open_store(raw_store, kind="rawr")


def test_unknown_kind_declared(raw_store):
    set_root_meta(raw_store, schema="pointcloud")
    with pytest.raises(StoreError, match=r"declares an unknown croptrail store kind 'pointcloud'; known: raw, poses"):
        open_store(raw_store)


def test_newer_schema_version(raw_store):
    set_root_meta(raw_store, version=SCHEMA_VERSIONS["raw"] + 1)
    with pytest.raises(
        StoreError, match=r"schema version 3, newer than the version 2 this croptrail reads. Upgrade croptrail"
    ):
        open_store(raw_store)


def test_older_schema_version(raw_store):
    set_root_meta(raw_store, version=SCHEMA_VERSIONS["raw"] - 1)
    with pytest.raises(
        StoreError, match=r"old schema version 1; this croptrail reads version 2. Re-run `croptrail extract`"
    ):
        open_store(raw_store)


def test_non_integer_schema_version(raw_store):
    set_root_meta(raw_store, version="1")
    with pytest.raises(StoreError, match=r"schema version '1' is not an integer"):
        open_store(raw_store)


@pytest.mark.parametrize(
    ("kind", "group", "array"),
    [
        ("raw", "rec0", "rgb"),
        ("raw", "rec0", "wheel/pose"),
        ("poses", "rec0", "pair/status"),
        ("sequences", "regular", "frames"),
        ("registration", "wheel/regular", "shift"),
    ],
)
def test_missing_required_array(make_store, kind, group, array):
    path = make_store(kind)
    shutil.rmtree(path / group / array)
    with pytest.raises(StoreError) as info:
        open_store(path)
    message = str(info.value)
    assert f"{group}: the required array {array!r} is missing" in message
    assert f"Re-run `{WRITER_STAGE[kind]}`" in message


def test_missing_optional_array_is_fine(raw_store):
    assert "gt_pose" not in open_store(raw_store).group("rec0")
    describe(open_store(raw_store))  # and describing skips it


def test_inconsistent_frame_counts(raw_store):
    rewrite_array(
        raw_store,
        "rec0",
        "rgb",
        np.zeros((FRAMES + 1, HEIGHT, WIDTH, 3), np.uint8),
        ("frame", "y", "x", "channel"),
        None,
    )
    with pytest.raises(
        StoreError, match=r"rec0/rgb has 6 along 'frame' but 'stamp_ns' has 5: the arrays of this group disagree"
    ):
        open_store(raw_store)


def test_wrong_dtype(raw_store):
    rewrite_array(raw_store, "rec0", "depth", np.zeros((FRAMES, HEIGHT, WIDTH), np.float32), ("frame", "y", "x"), "mm")
    with pytest.raises(StoreError, match=r"rec0/depth has dtype float32, the contract says uint16"):
        open_store(raw_store)


def test_wrong_dimension_names(raw_store):
    rewrite_array(raw_store, "rec0", "depth", np.zeros((FRAMES, HEIGHT, WIDTH), np.uint16), ("t", "y", "x"), "mm")
    with pytest.raises(StoreError, match=r"rec0/depth has dimension names \('t', 'y', 'x'\), the contract says"):
        open_store(raw_store)


def test_wrong_units(raw_store):
    rewrite_array(raw_store, "rec0", "depth", np.zeros((FRAMES, HEIGHT, WIDTH), np.uint16), ("frame", "y", "x"), "m")
    with pytest.raises(StoreError, match=r"rec0/depth has units 'm', the contract says 'mm'"):
        open_store(raw_store)


def test_wrong_fixed_size(raw_store):
    rewrite_array(raw_store, "rec0", "wheel_pose", np.zeros((FRAMES, 3, 4)), ("frame", "pose_row", "pose_col"), "m")
    with pytest.raises(StoreError, match=r"rec0/wheel_pose has size 3 along 'pose_row', which must be 4"):
        open_store(raw_store)


def test_missing_group_attrs(raw_store):
    group = zarr.open_group(str(raw_store / "rec0"), mode="r+")
    del group.attrs["K"]
    with pytest.raises(StoreError, match=r"rec0: required attrs \['K'\] are missing; re-run `croptrail extract`"):
        open_store(raw_store)


def test_missing_root_attrs(make_store):
    path = make_store("sequences")
    root = zarr.open_group(str(path), mode="r+")
    del root.attrs["splits"]
    with pytest.raises(StoreError, match=r"the root lacks the required attrs \['splits'\]"):
        open_store(path)


def test_store_without_groups(tmp_path):
    path = write_raw(tmp_path / "raw.zarr")
    shutil.rmtree(path / "rec0")
    with pytest.raises(StoreError, match=r"the raw store has no recording groups; it holds no data"):
        open_store(path)


def test_damaged_array_metadata(raw_store):
    (raw_store / "rec0" / "rgb" / "zarr.json").write_text("{not json")
    with pytest.raises(StoreError, match=r"rec0: cannot read the array 'rgb' \(JSONDecodeError.*the store is damaged"):
        open_store(raw_store)


# ------------------------------------------------------------------------------ one validation per process


def test_opening_twice_validates_once_and_a_replaced_store_is_validated_again(tmp_path):
    from data_schema.store import validation_count

    path = write_raw(tmp_path / "raw.zarr")
    before = validation_count()
    first = open_store(path, "raw")
    second = open_store(str(path), "raw")
    assert validation_count() == before + 1  # the second open reuses the validated store
    assert second.groups.keys() == first.groups.keys() and second.path == str(path)

    write_raw(path, recordings=("rec0", "rec1"))  # an atomic rewrite: new directory, new metadata files
    third = open_store(path, "raw")
    assert validation_count() == before + 2
    assert list(third.groups) == ["rec0", "rec1"]


def test_a_store_damaged_after_opening_is_validated_again(raw_store):
    open_store(raw_store)
    group = zarr.open_group(str(raw_store / "rec0"), mode="r+")
    del group.attrs["K"]
    with pytest.raises(StoreError, match=r"rec0: required attrs \['K'\] are missing"):
        open_store(raw_store)


def test_a_cached_store_still_checks_the_kind_asked_for(raw_store):
    open_store(raw_store, "raw")
    with pytest.raises(StoreError, match=r"is a croptrail 'raw' store, but a 'poses' store is needed here"):
        open_store(raw_store, "poses")
