"""Pass 1 of extract (``stages.extract.index``): the per-role handlers, notes as values, and which errors
count as a damaged bag.

A damaged bag is reported as one clear ``ExtractError`` ("reading failed part-way"); a bug in
croptrail's own handling of a message must surface as itself (a traceback), never as "the bag may be
truncated". Python warnings raised by libraries during extraction stay Python warnings: they are not
recording notes.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from conftest import no_store_left
from rosbags.rosbag1 import ReaderError

from stages.extract import ExtractConfig, ExtractError
from stages.extract import run as extract
from stages.extract.bagio import open_bag
from stages.extract.config import ROLES
from stages.extract.index import (
    IMAGE_ROLES,
    MESSAGE_HANDLERS,
    IndexState,
    index_bag,
    on_camera_info,
    on_ground_truth,
    on_imu,
    on_odom,
    on_tf,
    on_tf_static,
)


def _header(frame: str, sec: int = 1, nanosec: int = 0) -> SimpleNamespace:
    return SimpleNamespace(frame_id=frame, stamp=SimpleNamespace(sec=sec, nanosec=nanosec))


def _vec(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> SimpleNamespace:
    return SimpleNamespace(x=x, y=y, z=z)


def _transform(parent: str, child: str, x: float, sec: int = 1) -> SimpleNamespace:
    return SimpleNamespace(
        header=_header(parent, sec),
        child_frame_id=child,
        transform=SimpleNamespace(translation=_vec(x), rotation=SimpleNamespace(x=0.0, y=0.0, z=0.0, w=1.0)),
    )


def _pose(x: float) -> SimpleNamespace:
    return SimpleNamespace(position=_vec(x), orientation=SimpleNamespace(x=0.0, y=0.0, z=0.0, w=1.0))


# ----------------------------------------------------------------------------------------- handlers


def test_every_role_is_an_image_role_or_has_a_handler() -> None:
    assert set(MESSAGE_HANDLERS).isdisjoint(IMAGE_ROLES)
    assert set(MESSAGE_HANDLERS) | set(IMAGE_ROLES) == set(ROLES)


def test_camera_info_handler_keeps_the_first_message() -> None:
    state = IndexState(ExtractConfig())
    first, second = SimpleNamespace(k=1), SimpleNamespace(k=2)
    on_camera_info(state, first, 1, 1)
    on_camera_info(state, second, 2, 2)
    assert state.camera_info is first


def test_tf_handlers_split_odometry_from_the_rest_of_the_tree() -> None:
    state = IndexState(ExtractConfig(base_frame="base_link"))
    on_tf_static(state, SimpleNamespace(transforms=[_transform("base_link", "camera", 0.3)]), 0, 0)
    assert state.static_tf.lookup("base_link", "camera")[0, 3] == pytest.approx(0.3)
    msg = SimpleNamespace(transforms=[_transform("/odom", "base_link", 1.5, sec=7), _transform("map", "odom", 0.0)])
    on_tf(state, msg, 0, receive_ns=99)
    [(stamp, T)] = state.odom_tf
    assert stamp == 7_000_000_000 and T[0, 3] == pytest.approx(1.5)  # header stamp, not receive time
    assert state.odom_frame == "odom"  # leading slash dropped
    assert state.dynamic_tf.lookup("map", "odom") is not None and state.static_tf.lookup("map", "odom") is None

    receive = IndexState(ExtractConfig(base_frame="base_link", stamps="receive"))
    on_tf(receive, SimpleNamespace(transforms=[_transform("odom", "base_link", 1.0, sec=7)]), 0, receive_ns=99)
    assert receive.odom_tf[0][0] == 99


def test_odometry_ground_truth_and_imu_handlers() -> None:
    state = IndexState(ExtractConfig())
    twist = SimpleNamespace(twist=SimpleNamespace(linear=_vec(0.5), angular=_vec(z=0.1)), covariance=[0.0] * 36)
    odom = SimpleNamespace(header=_header("wheel_odom"), pose=SimpleNamespace(pose=_pose(2.0)), twist=twist)
    on_odom(state, odom, 5, 6)
    [(stamp, T, twist_cov)] = state.odom
    assert stamp == 5 and T[0, 3] == pytest.approx(2.0)
    np.testing.assert_allclose(twist_cov[:6], [0.5, 0, 0, 0, 0, 0.1])
    assert state.odom_frame == "wheel_odom"
    on_ground_truth(state, SimpleNamespace(pose=SimpleNamespace(pose=_pose(3.0))), 8, 9)
    assert state.gt[0][0] == 8 and state.gt[0][1][0, 3] == pytest.approx(3.0)
    imu = SimpleNamespace(header=_header("/imu_link"), angular_velocity=_vec(z=0.2), linear_acceleration=_vec(z=9.8))
    on_imu(state, imu, 10, 11)
    assert state.imu == [(10, (0.0, 0.0, 0.2), (0.0, 0.0, 9.8))] and state.imu_frame == "imu_link"


# ------------------------------------------------------------------------------ errors and notes


class _FailingReader:
    """A reader whose message stream breaks after ``good`` messages, as a truncated chunk does."""

    def __init__(self, reader: Any, good: int):
        self._reader, self._good = reader, good

    def messages(self, connections: Any) -> Any:
        for k, item in enumerate(self._reader.messages(connections=connections)):
            if k == self._good:
                raise ReaderError("Got only 351775 of requested 3988463924 bytes.")
            yield item

    def __getattr__(self, name: str) -> Any:
        return getattr(self._reader, name)


def test_a_reader_error_part_way_is_a_damaged_bag(simulated_bag: Any) -> None:
    bag = simulated_bag("ros1")
    with open_bag(bag) as reader, pytest.raises(ExtractError) as caught:
        index_bag(_FailingReader(reader, good=20), bag, ExtractConfig())
    message = str(caught.value)
    assert str(bag) in message and "reading failed part-way" in message and "ReaderError" in message
    assert "rosbag reindex" in message


def test_a_bug_in_a_handler_is_not_reported_as_a_damaged_bag(
    simulated_bag: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(state: IndexState, msg: Any, stamp_ns: int, receive_ns: int) -> None:
        raise AttributeError("a croptrail bug in the odometry handler")

    monkeypatch.setitem(MESSAGE_HANDLERS, "odom", broken)
    out = tmp_path / "raw.zarr"
    with pytest.raises(AttributeError, match="a croptrail bug"):
        extract(ExtractConfig(inputs=[str(simulated_bag("ros1"))], out=str(out)))
    no_store_left(out)


def test_library_warnings_are_not_recording_notes(
    simulated_bag: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import stages.extract.recording as recording

    real_plan = recording.plan_frames

    def chatty_plan(*args: Any, **kwargs: Any) -> Any:
        warnings.warn("a library has something to say", RuntimeWarning, stacklevel=1)
        return real_plan(*args, **kwargs)

    monkeypatch.setattr(recording, "plan_frames", chatty_plan)
    with pytest.warns(RuntimeWarning, match="a library has something to say"):
        (summary,) = extract(ExtractConfig(inputs=[str(simulated_bag("ros1"))], out=str(tmp_path / "raw.zarr")))
    assert summary.frames > 0
    assert not any("a library has something to say" in note for note in summary.warnings), summary.warnings


def test_unsorted_odometry_is_a_note_on_the_index(simulated_bag: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    """Re-sorted pose streams are reported as a value on the index, in the bag's own words."""
    import stages.extract.index as index_module

    real_odom = index_module.on_odom

    def shuffled_odom(state: IndexState, msg: Any, stamp_ns: int, receive_ns: int) -> None:
        real_odom(state, msg, stamp_ns, receive_ns)
        if len(state.odom) == 3:  # swap the 2nd and 3rd samples: out of order
            state.odom[1], state.odom[2] = state.odom[2], state.odom[1]

    monkeypatch.setitem(MESSAGE_HANDLERS, "odom", shuffled_odom)
    bag = simulated_bag("ros1")
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # notes are values: no warnings.warn any more
        with open_bag(bag) as reader:
            index = index_bag(reader, bag, ExtractConfig())
    assert any("odometry stamps were out of order or duplicated" in note for note in index.warnings), index.warnings
    assert np.all(np.diff(index.odom_stamps) > 0)
