"""``croptrail sequences``: paper Eq. 8 sampling, start-of-recording policy, seeding, splits, store, CLI, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zarr
from conftest import no_store_left, write_raw
from typer.testing import CliRunner

from data_schema import open_store
from data_schema.provenance import raw_fingerprint
from pipeline.cli import app
from pipeline.params import ParamsError, stage_config
from stages.sequences import SequencesConfig, SequencesError, SpacingMode, SplitConfig, draw_frames
from stages.sequences import run as sequences
from stages.sequences.sampling import split_counts

RECS = ("rec_a", "rec_b", "rec_c", "rec_d")


@pytest.fixture
def raw40(tmp_path: Path) -> Path:
    """Four recordings of 40 frames, labelled on even frames (conftest's builder: labelled = frame % 2 == 0)."""
    return write_raw(tmp_path / "raw.zarr", recordings=RECS, frames=40)


#: The small stores here hold 1-4 recordings; the default counts (4 eval recordings) are for the built-in data.
SHARES = SplitConfig(fractions={"train": 0.7, "val": 0.15, "eval": 0.15})


#: Three random draws per labelled frame, so that the tests below see variants (the default is the authors' one).
SPACINGS = {"regular": SpacingMode(delta_max=1), "random": SpacingMode(delta_max=6, variants=3)}


def run(raw: Path, out: Path, **kwargs) -> object:
    return sequences(SequencesConfig(raw=str(raw), out=str(out), **{"splits": SHARES, "spacings": SPACINGS, **kwargs}))


def group(out: Path, spacing: str) -> dict[str, np.ndarray]:
    g = open_store(out, kind="sequences").group(spacing)
    return {name: np.asarray(g[name][:]) for name in ("recording", "frames", "split", "variant", "clamped")}


# ---------------------------------------------------------------------------------------- sampling


@pytest.mark.slow
def test_regular_spacing_is_consecutive_frames_ending_on_each_labelled_frame(raw40, tmp_path):
    run(raw40, tmp_path / "s.zarr")
    g = group(tmp_path / "s.zarr", "regular")
    assert len(g["frames"]) == 4 * 20  # every labelled frame of every recording, once
    for frames, clamped in zip(g["frames"], g["clamped"], strict=True):
        f = frames[-1]
        assert f % 2 == 0  # ends on a labelled frame
        np.testing.assert_array_equal(frames, np.maximum(np.arange(f - 4, f + 1), 0))
        assert clamped == max(0, 4 - f)
    assert (g["variant"] == 0).all()


@pytest.mark.slow
def test_random_spacing_follows_eq8(raw40, tmp_path):
    run(raw40, tmp_path / "s.zarr", start="drop")
    g = group(tmp_path / "s.zarr", "random")
    gaps = np.diff(g["frames"], axis=1)
    assert gaps.min() >= 1 and gaps.max() <= 6  # δ ~ U{1..6}, strictly increasing
    assert g["frames"].shape[1] == 5
    assert (g["frames"][:, -1] % 2 == 0).all()
    # every labelled frame with room for the longest sample has its 3 variants
    for r in range(4):
        mine = g["recording"] == r
        for f in range(24, 40, 2):
            assert sorted(g["variant"][mine & (g["frames"][:, -1] == f)].tolist()) == [0, 1, 2]


def test_gaps_are_uniform_over_1_to_delta_max():
    draw = draw_frames(np.arange(100, 3100), length=5, delta_max=6, variants=1, seed=0, spacing="random", recording="r")
    counts = np.bincount(np.diff(draw.frames, axis=1).ravel(), minlength=7)[1:]
    expected = draw.frames.shape[0] * 4 / 6
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 20.5, counts  # chi-square, 5 degrees of freedom, p ~ 0.001


@pytest.mark.slow
def test_start_policy_clamp_repeats_frame_zero(raw40, tmp_path):
    run(raw40, tmp_path / "s.zarr", start="clamp")
    g = group(tmp_path / "s.zarr", "random")
    starts = g["frames"][g["clamped"] > 0]
    assert len(starts) > 0 and (starts[:, 0] == 0).all()
    assert (np.diff(g["frames"], axis=1) >= 0).all()  # monotone; repeats only at the start
    for frames, clamped in zip(g["frames"], g["clamped"], strict=True):
        assert (frames[:clamped] == 0).all()  # the clamped positions repeat frame 0 ...
        assert (np.diff(frames[clamped:]) >= 1).all()  # ... the rest is as drawn
    # every labelled frame is the end of a sample, like a still-image model sees them
    assert len(g["frames"]) == 4 * 20 * 3


@pytest.mark.slow
def test_start_policy_drop_keeps_full_histories_only(raw40, tmp_path):
    summary = run(raw40, tmp_path / "s.zarr", start="drop")
    g = group(tmp_path / "s.zarr", "regular")
    assert (g["frames"] >= 0).all() and (g["clamped"] == 0).all()
    assert g["frames"][:, -1].min() == 4  # frames 0 and 2 cannot have 4 frames before them
    assert len(g["frames"]) == 4 * 18
    assert summary.at_start["regular"] == 4 * 2
    assert (np.diff(group(tmp_path / "s.zarr", "random")["frames"], axis=1) >= 1).all()
    assert open_store(tmp_path / "s.zarr").group("random").attrs["start_policy"] == "drop"


@pytest.mark.slow
def test_seeded_reproducible_and_stable(raw40, tmp_path):
    run(raw40, tmp_path / "a.zarr")
    run(raw40, tmp_path / "b.zarr")
    run(raw40, tmp_path / "c.zarr", seed=1)
    a, b, c = (group(tmp_path / f"{n}.zarr", "random") for n in "abc")
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])
    assert not np.array_equal(a["frames"], c["frames"])
    # a recording's samples do not change when other recordings come or go
    fewer = write_raw(tmp_path / "raw2.zarr", recordings=("rec_c",), frames=40)
    run(fewer, tmp_path / "d.zarr", splits=SplitConfig(counts={"train": "rest", "val": 0, "eval": 0}))
    d = group(tmp_path / "d.zarr", "random")
    np.testing.assert_array_equal(d["frames"], a["frames"][a["recording"] == 2])


# ------------------------------------------------------------------------------------------- splits


def test_split_counts():
    assert split_counts(4, [0.7, 0.15, 0.15]) == [2, 1, 1]
    assert split_counts(2, [0.7, 0.15, 0.15]) == [1, 1, 0]
    assert split_counts(10, [0.7, 0.15, 0.15]) == [7, 2, 1]
    assert split_counts(1, [0.7, 0.15, 0.15]) == [1, 0, 0]
    assert split_counts(3, [1.0, 0.0, 0.0]) == [3, 0, 0]


def test_split_by_recording_never_mixes_a_recording(raw40, tmp_path):
    summary = run(raw40, tmp_path / "s.zarr")
    store = open_store(tmp_path / "s.zarr")
    assert store.root.attrs["splits"] == ["train", "val", "eval"]
    assert sorted(len(v) for v in summary.split_of_recording.values()) == [1, 1, 2]
    for spacing in ("regular", "random"):
        g = group(tmp_path / "s.zarr", spacing)
        for r in range(4):
            assert len(np.unique(g["split"][g["recording"] == r])) == 1
    assert summary.samples["regular"] == {"train": 40, "val": 20, "eval": 20}


@pytest.mark.slow
def test_split_by_recording_counts(raw40, tmp_path):
    summary = run(raw40, tmp_path / "s.zarr", splits=SplitConfig(counts={"train": "rest", "val": 1, "eval": 2}))
    assert {k: len(v) for k, v in summary.split_of_recording.items()} == {"train": 1, "val": 1, "eval": 2}
    assert summary.samples["regular"] == {"train": 20, "val": 20, "eval": 40}
    again = run(raw40, tmp_path / "t.zarr", splits=SplitConfig(counts={"train": "rest", "val": 1, "eval": 2}))
    assert again.split_of_recording == summary.split_of_recording  # seeded order
    exact = run(raw40, tmp_path / "u.zarr", splits=SplitConfig(counts={"train": 2, "val": 1, "eval": 1}))
    assert {k: len(v) for k, v in exact.split_of_recording.items()} == {"train": 2, "val": 1, "eval": 1}


@pytest.mark.parametrize(
    ("counts", "message"),
    [
        ({"train": "rest", "val": 1, "eval": 4}, r"asks for 5 recording\(s\), but .* holds 4. Record or simulate more"),
        ({"train": 1, "val": 1, "eval": 1}, r"asks for 3 recording\(s\), but .* holds 4. Give one split the rest"),
    ],
)
def test_split_counts_that_do_not_fit(raw40, tmp_path, counts, message):
    with pytest.raises(SequencesError, match=message):
        run(raw40, tmp_path / "s.zarr", splits=SplitConfig(counts=counts))
    no_store_left(tmp_path / "s.zarr")


def test_eval_split_without_labelled_frames_is_an_error(tmp_path):
    raw = write_raw(tmp_path / "raw.zarr", recordings=RECS, frames=40)
    order = sequences_order()
    for name in order[-2:]:  # the recordings the seeded order puts last: the eval split's
        zarr.open_group(str(raw / name), mode="r+")["labeled"][:] = False
    with pytest.raises(
        SequencesError,
        match=r"split 'eval' of .* has no labelled frame \(recordings without labels: .*"
        r"Give it recordings with labels",
    ):
        run(raw, tmp_path / "s.zarr", splits=SplitConfig(counts={"train": "rest", "val": 1, "eval": 2}))
    no_store_left(tmp_path / "s.zarr")


def sequences_order() -> list[str]:
    from stages.sequences.sampling import order_recordings

    return order_recordings(list(RECS), 0)


@pytest.mark.slow
def test_split_by_list(raw40, tmp_path):
    stamp_c10 = int(zarr.open_group(str(raw40), mode="r")["rec_c"]["stamp_ns"][10])
    lists = {"train": ["rec_a", "rec_b"], "val": ["rec_c#0", "rec_c#2", f"rec_c@{stamp_c10}"], "eval": ["rec_d"]}
    summary = run(raw40, tmp_path / "s.zarr", splits=SplitConfig(by="list", lists=lists, unlisted="drop"))
    g = group(tmp_path / "s.zarr", "regular")
    val = g["split"] == 1
    assert sorted(g["frames"][val, -1].tolist()) == [0, 2, 10] and (g["recording"][val] == 2).all()
    assert summary.samples["regular"] == {"train": 40, "val": 3, "eval": 20}


@pytest.mark.parametrize(
    ("lists", "unlisted", "message"),
    [
        ({"train": ["rec_x"]}, "drop", r"names recording 'rec_x'.*its recordings are: rec_a, rec_b, rec_c, rec_d"),
        ({"train": ["rec_a#3"]}, "drop", r"frame 3 of recording rec_a is not labelled"),
        ({"train": ["rec_a#99"]}, "drop", r"recording rec_a has frames 0..39, not 99"),
        ({"train": ["rec_a@12"]}, "drop", r"recording rec_a has no frame stamped 12 ns"),
        ({"train": ["rec_a#x"]}, "drop", r"an integer is expected"),
        (
            {"train": ["rec_a"], "val": ["rec_a#4"]},
            "drop",
            r"frame 4 of recording rec_a is in split 'train' and in 'val'",
        ),
        ({"train": ["rec_a"]}, "error", r"leave 60 labelled frame\(s\) .* in no split \(rec_b#0, rec_b#2"),
    ],
)
def test_split_list_errors(raw40, tmp_path, lists, unlisted, message):
    with pytest.raises(SequencesError, match=message):
        run(raw40, tmp_path / "s.zarr", splits=SplitConfig(by="list", lists=lists, unlisted=unlisted))
    no_store_left(tmp_path / "s.zarr")


# --------------------------------------------------------------------------------- store, errors, CLI


def test_store_layout_and_provenance(raw40, tmp_path):
    run(raw40, tmp_path / "s.zarr")
    store = open_store(tmp_path / "s.zarr", kind="sequences")
    assert store.root.attrs["recordings"] == list(RECS)
    assert store.provenance["extract_run"] == raw_fingerprint(open_store(raw40))
    attrs = store.group("random").attrs
    assert (attrs["delta_max"], attrs["variants"], attrs["length"], attrs["seed"]) == (6, 3, 5, 0)
    assert store.group("regular")["frames"].dtype == np.int32


def test_no_labelled_frame_is_an_error(tmp_path):
    raw = write_raw(tmp_path / "raw.zarr", frames=3)
    zarr.open_group(str(raw / "rec0"), mode="r+")["labeled"][:] = False
    with pytest.raises(SequencesError, match=r"no sample could be drawn — no recording has a labelled frame"):
        run(raw, tmp_path / "s.zarr")
    no_store_left(tmp_path / "s.zarr")


def test_bad_parameters(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("params.yaml").write_text("sequences:\n  spacings:\n    regular: {delta_max: 1, variants: 2}\n")
    with pytest.raises(ParamsError, match=r"variants must be 1"):
        stage_config("sequences", SequencesConfig)
    Path("params.yaml").write_text("sequences:\n  splits:\n    fractions: {train: 0.5, val: 0.2}\n")
    with pytest.raises(ParamsError, match=r"split fractions must sum to 1"):
        stage_config("sequences", SequencesConfig)
    Path("params.yaml").write_text("sequences:\n  length: 1\n")
    with pytest.raises(ParamsError, match=r"'sequences.length'"):
        stage_config("sequences", SequencesConfig)
    with pytest.raises(ValueError, match=r"splits.by 'list' needs splits.lists"):
        SplitConfig(by="list")
    with pytest.raises(ValueError, match=r"only one split can take the rest"):
        SplitConfig(counts={"train": "rest", "eval": "rest"})
    with pytest.raises(ValueError, match=r"fractions and splits.counts both given"):
        SplitConfig(counts={"train": "rest"}, fractions={"train": 1.0})
    with pytest.raises(ValueError, match=r"counts\['eval'\] must be a number of recordings"):
        SplitConfig(counts={"train": "rest", "eval": -1})
    assert SplitConfig(counts=None).fractions == {"train": 0.7, "val": 0.15, "eval": 0.15}  # counts: null
    assert SpacingMode(delta_max=6, variants=3).variants == 3


def test_cli(raw40, tmp_path):
    runner = CliRunner()
    params = tmp_path / "params.yaml"  # the default params.yaml asks for more recordings than raw40 has
    params.write_text("sequences:\n  splits: {counts: {train: rest, val: 1, eval: 2}}\n")
    result = runner.invoke(
        app,
        [
            "sequences",
            "--raw",
            str(raw40),
            "--out",
            str(tmp_path / "s.zarr"),
            "--start",
            "drop",
            "--params",
            str(params),
        ],
    )
    assert result.exit_code == 0, result.output
    assert open_store(tmp_path / "s.zarr").group("regular").attrs["start_policy"] == "drop"
    assert "eval: " in result.output
    bad = runner.invoke(app, ["sequences", "--raw", str(tmp_path / "nothing.zarr"), "--out", str(tmp_path / "t.zarr")])
    assert bad.exit_code == 2 and "no store at" in bad.output and "Traceback" not in bad.output


@pytest.mark.parametrize(
    ("splits", "empty"),
    [
        (SHARES, "'val', 'eval'"),  # fractions 0.7/0.15/0.15 of one recording: (1, 0, 0) -> val, eval empty
        (SplitConfig(counts={"train": "rest", "val": 1, "eval": 1}), "'train'"),  # the rest of two is none
    ],
)
def test_a_split_asking_for_recordings_and_getting_none_is_refused(tmp_path, splits, empty):
    raw = write_raw(tmp_path / "raw.zarr", recordings=("rec_a", "rec_b"), frames=40)
    if empty == "'val', 'eval'":
        raw = write_raw(tmp_path / "raw1.zarr", recordings=("rec_a",), frames=40)
    with pytest.raises(SequencesError, match=rf"split\(s\) {empty} would hold no recording: .* holds \d recording"):
        run(raw, tmp_path / "s.zarr", splits=splits)
    assert not (tmp_path / "s.zarr").exists()
    # a split given 0 is empty on purpose
    run(raw, tmp_path / "ok.zarr", splits=SplitConfig(counts={"train": "rest", "val": 0, "eval": 0}))


def test_cli_splits_flag_and_small_split_warning(raw40, tmp_path):
    """--splits sets whole-recording counts from the command line; a train or eval split of fewer than 2
    recordings is warned about (evaluate marks nothing with one eval recording)."""
    runner = CliRunner()
    out = tmp_path / "s.zarr"
    result = runner.invoke(
        app, ["sequences", "--raw", str(raw40), "--out", str(out), "--splits", "train=rest,val=1,eval=1", "--json"]
    )
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert {k: len(v) for k, v in data["split_of_recording"].items()}["eval"] == 1
    assert any("split 'eval' holds 1 recording(s)" in w for w in data["warnings"])
    assert not any("split 'val'" in w for w in data["warnings"])


@pytest.mark.parametrize(
    ("flag", "message"),
    [
        ("train=rest,test=1", "unknown split 'test'; the stages read train, val, eval"),
        ("train=rest,val=x", "val='x' is neither a number of recordings nor rest"),
        ("train", "write NAME=COUNT pairs"),
        ("train=rest,train=1", "split 'train' is given twice"),
        ("train=1,val=1,eval=9", "asks for 11 recording(s)"),
    ],
)
def test_cli_bad_splits_flag(raw40, tmp_path, flag, message):
    out = tmp_path / "s.zarr"
    result = CliRunner().invoke(app, ["sequences", "--raw", str(raw40), "--out", str(out), "--splits", flag])
    assert result.exit_code == 2, result.output
    assert message in " ".join(result.output.split()) and "Traceback" not in result.output
    assert not out.exists()
