"""The per-kind writers of data_schema: stages hand over typed values, the writers alone know the array
names, and what they write reads back through the typed readers unchanged."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from data_schema.errors import StoreError
from data_schema.poses import PairQuality, PosesAttrs, PosesStore, PosesWriter
from data_schema.registration import RegistrationWriter
from data_schema.sequences import SequencesWriter
from data_schema.store import create_store


def _pairs(n: int, rng: np.random.Generator) -> PairQuality:
    values = {}
    for item in fields(PairQuality):
        if item.name in ("source", "target"):
            values[item.name] = np.arange(n, dtype=np.int32) + (item.name == "target")
        elif item.name in ("status", "flags"):
            values[item.name] = rng.integers(0, 6, n).astype(np.uint8)
        elif item.name in ("motion", "prior"):
            values[item.name] = np.tile(np.eye(4), (n, 1, 1)) + rng.normal(0, 0.01, (n, 4, 4))
        else:
            values[item.name] = rng.random(n).astype(np.float32)
    return PairQuality(**values)


def test_poses_writer_round_trips_every_pair_array(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    pairs = _pairs(5, rng)
    trajectory = np.tile(np.eye(4), (6, 1, 1))
    with create_store(tmp_path / "poses.zarr", "poses") as writer:
        PosesWriter(writer).recording(
            "rec0",
            PosesAttrs(T_base_camera=np.eye(4).tolist()),
            np.arange(6, dtype=np.int64),
            {"wheel": trajectory, "refined": trajectory},
            pairs,
        )
    back = PosesStore.open(str(tmp_path / "poses.zarr")).recording("rec0").pairs()
    for item in fields(PairQuality):
        want, got = getattr(pairs, item.name), getattr(back, item.name)
        np.testing.assert_array_equal(got, want.astype(got.dtype), err_msg=item.name)
    np.testing.assert_array_equal(back.edges, np.stack([np.arange(5), np.arange(1, 6)], axis=1))


def test_poses_writer_refuses_a_pose_source_the_contract_lacks(tmp_path: Path) -> None:
    pairs = _pairs(1, np.random.default_rng(1))
    with pytest.raises(StoreError, match="unknown pose source"), create_store(tmp_path / "poses.zarr", "poses") as w:
        PosesWriter(w).recording(
            "rec0", PosesAttrs(T_base_camera=np.eye(4).tolist()), np.arange(2), {"lidar": np.eye(4)[None]}, pairs
        )
    assert not (tmp_path / "poses.zarr").exists()  # nothing half-written


def test_a_writer_refuses_a_store_of_another_kind(tmp_path: Path) -> None:
    with create_store(tmp_path / "poses.zarr", "poses") as writer:
        with pytest.raises(StoreError, match="writes sequences stores"):
            SequencesWriter(writer)
        with pytest.raises(StoreError, match="writes registration stores"):
            RegistrationWriter(writer)
        PosesWriter(writer).recording(
            "rec0",
            PosesAttrs(T_base_camera=np.eye(4).tolist()),
            np.arange(2, dtype=np.int64),
            {"wheel": np.tile(np.eye(4), (2, 1, 1)), "refined": np.tile(np.eye(4), (2, 1, 1))},
            _pairs(1, np.random.default_rng(2)),
        )


def test_sequences_writer_round_trips_and_targets_name_each_samples_labelled_frame(tmp_path: Path) -> None:
    from data_schema.sequences import SequencesRootAttrs, SequencesStore, SpacingAttrs, SpacingSamples

    samples = SpacingSamples(
        recording=np.array([0, 0, 1, 1], np.int32),
        frames=np.array([[0, 1, 2], [4, 5, 6], [0, 1, 2], [7, 8, 9]], np.int32),
        split=np.array([0, 1, 1, 0], np.uint8),
        variant=np.zeros(4, np.int32),
        clamped=np.zeros(4, np.uint8),
    )
    root = SequencesRootAttrs(recordings=["a", "b"], splits=["train", "eval"])
    with create_store(tmp_path / "sequences.zarr", "sequences", root_attrs=root.to_attrs()) as writer:
        SequencesWriter(writer).spacing("regular", SpacingAttrs(delta_max=1, seed=0, length=3), samples)
    store = SequencesStore.open(str(tmp_path / "sequences.zarr"))
    np.testing.assert_array_equal(store.spacing("regular").frames[...], samples.frames)
    assert store.targets("regular", "eval") == [("a", 6), ("b", 2)]
    assert store.targets("regular", "train") == [("a", 2), ("b", 9)]
    with pytest.raises(StoreError, match="has no split 'val'"):
        store.targets("regular", "val")
