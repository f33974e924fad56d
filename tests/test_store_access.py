"""Typed per-kind access: attrs models round-trip what the stages store, readers name what is wrong."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr
from conftest import FRAMES, HEIGHT, WIDTH, write_raw

from data_schema import (
    POSE_SOURCES,
    Camera,
    KissIcpInfo,
    PosesAttrs,
    RawAttrs,
    RawStore,
    RegistrationAttrs,
    RegistrationRootAttrs,
    RegistrationStore,
    SequencesRootAttrs,
    SequencesStore,
    SpacingAttrs,
    StoreError,
    check_matches,
    create_store,
    write_shift_encoding,
)

BAG_ATTRS = {
    "K": [[100.0, 0.0, 31.5], [0.0, 100.0, 23.5], [0.0, 0.0, 1.0]],
    "distortion": [0.0] * 5,
    "image_size": [64, 48],
    "T_base_camera": np.eye(4).tolist(),
    "T_base_imu": None,
    "class_names": ["soil", "crop"],
    "frame_ids": {"odom": "odom", "base": "base_link", "camera": "cam", "imu": None},
    "topics": {"rgb": "/rgb"},
    "depth_units": "mm",
    "source": {"bag": "x.bag", "size_bytes": 3},
    "summary": {"frames": 3},
}


def test_raw_attrs_round_trip_keeps_keys_order_and_values():
    attrs = RawAttrs.from_attrs(BAG_ATTRS, "raw.zarr/rec0")
    assert json.dumps(attrs.to_attrs()) == json.dumps(BAG_ATTRS)  # the same bytes when stored
    assert attrs.T_base_imu is None and attrs.records_T_base_imu
    layout = {k: v for k, v in BAG_ATTRS.items() if k != "T_base_imu"}
    layout = {
        **{k: layout[k] for k in list(layout)[:7]},
        "image_sets": {"train": [1]},
        **dict(list(layout.items())[7:]),
    }
    parsed = RawAttrs.from_attrs(layout, "raw.zarr/rec0")
    assert not parsed.records_T_base_imu and parsed.image_sets == {"train": [1]}
    assert json.dumps(parsed.to_attrs()) == json.dumps(layout)  # no T_base_imu key appears
    extra = RawAttrs.from_attrs({**BAG_ATTRS, "note": "kept"}, "w")
    assert extra.extra == {"note": "kept"} and list(extra.to_attrs())[-1] == "note"


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"K": [[1.0, 0.0], [0.0, 1.0]]}, r"raw.zarr/rec0: the attribute 'K' should be a 3x3 matrix"),
        ({"image_size": [64]}, r"'image_size' should be a list of 2 integers"),
        ({"class_names": "soil"}, r"'class_names' should be a list of strings"),
    ],
)
def test_raw_attrs_errors_name_the_group_the_attribute_and_the_stage(change, message):
    with pytest.raises(StoreError, match=message + r".*Re-run `croptrail extract`"):
        RawAttrs.from_attrs({**BAG_ATTRS, **change}, "raw.zarr/rec0")
    missing = {k: v for k, v in BAG_ATTRS.items() if k != "topics"}
    with pytest.raises(StoreError, match=r"the attribute 'topics' is missing"):
        RawAttrs.from_attrs(missing, "raw.zarr/rec0")


def test_raw_recording_gives_camera_streams_and_lazy_arrays(tmp_path):
    store = RawStore.open(write_raw(tmp_path / "raw.zarr"))
    assert store.names == ["rec0"] and "rec0" in store
    rec = store.recording("rec0")
    assert isinstance(rec.camera, Camera)
    assert (rec.camera.width, rec.camera.height) == (WIDTH, HEIGHT) and rec.camera.K.shape == (3, 3)
    assert rec.frames == FRAMES and rec.rgb.shape == (FRAMES, HEIGHT, WIDTH, 3)
    assert rec.gt_pose is None and rec.streams.imu is None and rec.streams.wheel.twist_covariance is None
    assert rec.attrs.T_base_imu is None and not rec.attrs.records_T_base_imu
    with pytest.raises(StoreError, match=r"has no recording group 'nope'; it has: rec0"):
        store.recording("nope")


def test_camera_scaled_keeps_pixel_centres():
    camera = Camera(np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]]), 64, 48, np.eye(4))
    K = camera.scaled(2)
    assert (K[0, 0], K[0, 2], K[1, 2]) == (50.0, 15.5, 11.5)
    assert not camera.has_distortion
    assert Camera(camera.K, 64, 48, np.eye(4), np.array([0.1, 0, 0, 0, 0])).has_distortion


def test_poses_attrs_store_kiss_icp_as_null_when_it_did_not_run():
    attrs = PosesAttrs(T_base_camera=np.eye(4).tolist(), method="hybrid", kiss_icp=None)
    assert attrs.to_attrs() == {"T_base_camera": np.eye(4).tolist(), "method": "hybrid", "kiss_icp": None}
    info = KissIcpInfo("ok", "done", 3, {"tracking": True, "reason": "agrees"})
    stored = PosesAttrs(T_base_camera=np.eye(4).tolist(), kiss_icp=info).to_attrs()
    assert list(stored["kiss_icp"]) == ["status", "message", "frames", "tracking", "reason"]
    assert PosesAttrs.from_attrs(stored, "poses.zarr/rec0").kiss_icp == info
    only_extrinsic = PosesAttrs.from_attrs({"T_base_camera": np.eye(4).tolist()}, "w")
    assert only_extrinsic.kiss_icp is None and "kiss_icp" not in only_extrinsic.to_attrs()
    assert POSE_SOURCES == ("wheel", "refined", "kiss_icp", "rgbd_odom", "gt")


def _sequences_and_registration(tmp_path, registered_frames=None, recordings=("rec0",)):
    frames = np.array([[0, 1, 2], [1, 2, 3]], np.int32)
    with create_store(
        tmp_path / "s.zarr", "sequences", root_attrs=SequencesRootAttrs(["rec0"], ["train", "val"]).to_attrs()
    ) as writer:
        group = writer.group("regular", attrs=SpacingAttrs(delta_max=1, seed=0, length=3, variants=1))
        writer.write_array(group, "recording", np.zeros(2, np.int32))
        writer.write_array(group, "frames", frames)
        writer.write_array(group, "split", np.array([0, 1], np.uint8))
        writer.write_array(group, "variant", np.zeros(2, np.int32))
    samples = SpacingAttrs.from_attrs({"delta_max": 1, "seed": 0, "length": 3, "variants": 1}, "s")
    with create_store(
        tmp_path / "r.zarr", "registration", root_attrs=RegistrationRootAttrs(list(recordings)).to_attrs()
    ) as writer:
        attrs = RegistrationAttrs.for_samples("wheel", "regular", (4, 3), samples)
        group = writer.group("wheel/regular", attrs=attrs)
        shift = writer.write_array(group, "shift", np.zeros((2, 2, 3, 4, 2), np.int16))
        write_shift_encoding(shift, 0.25)
        writer.write_array(group, "target_depth", np.zeros((2, 2, 3, 4), np.uint16))
        writer.write_array(group, "valid_fraction", np.zeros((2, 2), np.float32))
        writer.write_array(group, "recording", np.zeros(2, np.int32))
        writer.write_array(group, "frames", frames if registered_frames is None else registered_frames)
    return SequencesStore.open(tmp_path / "s.zarr"), RegistrationStore.open(tmp_path / "r.zarr")


def test_sequences_and_registration_readers(tmp_path):
    sequences, registration = _sequences_and_registration(tmp_path)
    assert sequences.recordings == ["rec0"] and sequences.splits == ["train", "val"]
    assert sequences.split_index("val") == 1 and sequences.spacing("regular").samples == 2
    assert sequences.spacing("regular").attrs == SpacingAttrs(1, 0, 3, 1)
    group = check_matches(registration, sequences, "wheel", "regular")
    assert group.attrs.image_size == [4, 3] and group.attrs.variants == 1 and group.attrs.start_policy is None
    assert list(group.group.attrs) == [
        "pose_source",
        "spacing",
        "image_size",
        "delta_max",
        "seed",
        "length",
        "variants",
    ]
    shift, depth = group.read_pairs(0)
    assert group.scale == 0.25 and shift.shape == (2, 3, 4, 2) and depth.shape == (2, 3, 4)
    with pytest.raises(StoreError, match=r"has no split 'test'; it has \['train', 'val'\]"):
        sequences.split_index("test")


def test_check_matches_names_each_mismatch(tmp_path):
    sequences, registration = _sequences_and_registration(tmp_path / "a")
    with pytest.raises(
        StoreError, match=r"no registration for pose source 'gt'.*pose sources there for regular: wheel"
    ):
        check_matches(registration, sequences, "gt", "regular")
    sequences, registration = _sequences_and_registration(tmp_path / "b", np.array([[0, 1, 2], [0, 2, 3]], np.int32))
    with pytest.raises(StoreError, match=r"was computed for other samples than"):
        check_matches(registration, sequences, "wheel", "regular")
    sequences, registration = _sequences_and_registration(tmp_path / "c", recordings=("other",))
    with pytest.raises(StoreError, match=r"was computed for recordings \['other'\]"):
        check_matches(registration, sequences, "wheel", "regular")


def test_registration_attrs_keep_unknown_attributes(tmp_path):
    stored = {"pose_source": "wheel", "spacing": "regular", "image_size": [4, 3], "note": "from another tool"}
    attrs = RegistrationAttrs.from_attrs(stored, "r.zarr/wheel/regular")
    assert attrs.extra == {"note": "from another tool"} and attrs.to_attrs() == stored
    assert not attrs.identity
    group = zarr.open_group(str(tmp_path), mode="w")
    group.attrs.update(attrs.to_attrs())
    assert RegistrationAttrs.from_attrs(group.attrs.asdict(), "w") == attrs


def test_the_identity_marker_is_a_field_stored_only_when_true():
    """The study's ablation store says so in its attrs; ordinary stores carry no trace of the field."""
    plain = RegistrationAttrs(pose_source="wheel", spacing="regular")
    assert "identity" not in plain.to_attrs()
    marked = RegistrationAttrs(pose_source="wheel", spacing="regular", identity=True)
    assert list(marked.to_attrs())[-1] == "identity"
    assert RegistrationAttrs.from_attrs(marked.to_attrs(), "r").identity
    assert RegistrationRootAttrs.from_attrs(RegistrationRootAttrs(["a"], identity=True).to_attrs(), "r").identity
    assert RegistrationRootAttrs(["a"]).to_attrs() == {"recordings": ["a"]}
