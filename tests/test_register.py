"""``croptrail register``: the cache of Δ and z_j — layout, round trip, precision, parallelism, bad inputs, CLI.

Inputs: one simulated field recording (conftest ``registration_sim``), a poses store built from its
wheel and ground-truth poses (``reg_helpers``; the refine stage writes the real one), and sequences
drawn by the sequences stage.
"""

from __future__ import annotations

import multiprocessing
import shutil
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from conftest import no_store_left, snapshot, write_raw
from reg_helpers import write_poses_from_raw
from typer.testing import CliRunner

from data_schema import StoreError, open_store
from data_schema.provenance import raw_fingerprint, sequences_fingerprint
from data_schema.registration import decode_depth, decode_shift, encode_shift, read_pairs, shift_scale
from models.registration import compute_shift, relative_camera_motion, warp
from pipeline.cli import app
from stages.register import RegisterConfig, RegisterError
from stages.register import run as register
from stages.register.work import _encode
from stages.runtime import NullProgress, StageContext
from stages.sequences import SequencesConfig, SpacingMode, SplitConfig
from stages.sequences import run as draw_sequences

REC = "field_0000_000"


@pytest.fixture(scope="module")
def inputs(registration_sim: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("register-inputs")
    poses = write_poses_from_raw(registration_sim, base / "poses.zarr")
    seqs = base / "sequences.zarr"
    spacings = {"regular": SpacingMode(delta_max=1), "random": SpacingMode(delta_max=4, variants=2)}
    draw_sequences(
        SequencesConfig(
            raw=str(registration_sim),
            out=str(seqs),
            spacings=spacings,
            splits=SplitConfig(counts={"train": "rest", "val": 0, "eval": 0}),
        )
    )
    return {"raw": registration_sim, "poses": poses, "sequences": seqs, "base": base}


def config(inputs: dict[str, Path], out: Path, **kwargs) -> RegisterConfig:
    return RegisterConfig(
        raw=str(inputs["raw"]), poses=str(inputs["poses"]), sequences=str(inputs["sequences"]), out=str(out), **kwargs
    )


@pytest.fixture(scope="module")
def registered(inputs: dict[str, Path]) -> tuple[Path, object]:
    out = inputs["base"] / "registration.zarr"
    summary = register(config(inputs, out, shard_samples=4, batch_pairs=3))
    return out, summary


def frames_of(raw: Path) -> dict[str, np.ndarray]:
    g = zarr.open_group(str(raw), mode="r")[REC]
    return {
        "depth": g["depth"][:].astype(np.float32) / 1000,
        "gt": g["gt_pose"][:],
        "wheel": g["wheel_pose"][:],
        "E": np.asarray(g.attrs["T_base_camera"]),
        "K": np.asarray(g.attrs["K"]),
    }


# ---------------------------------------------------------------------------------- layout, round trip


@pytest.mark.slow
def test_store_layout_mirrors_the_sequences(inputs, registered):
    out, summary = registered
    store = open_store(out, kind="registration")
    assert sorted(store.groups) == [f"{s}/{m}" for s in ("gt", "refined", "wheel") for m in ("random", "regular")]
    seqs = open_store(inputs["sequences"])
    for name, group in store.groups.items():
        source, spacing = name.split("/")
        n = seqs.group(spacing)["frames"].shape[0]
        assert group["shift"].shape == (n, 4, 240, 320, 2) and group["shift"].dtype == np.int16
        assert group["shift"].shards == (min(4, n), 4, 240, 320, 2) and group["shift"].chunks == (1, 1, 240, 320, 2)
        assert group["target_depth"].dtype == np.uint16 and group["target_depth"].attrs["units"] == "mm"
        np.testing.assert_array_equal(group["frames"][:], seqs.group(spacing)["frames"][:])
        assert group.attrs["pose_source"] == source and group.attrs["spacing"] == spacing
        assert group["shift"].attrs["scale_factor"] == shift_scale(320, 240) == 1 / 64
    assert store.provenance["extract_run"] == raw_fingerprint(open_store(inputs["raw"]))
    assert store.provenance["sequences_fingerprint"] == sequences_fingerprint(seqs)
    assert summary.pairs == sum(g["frames"].shape[0] for g in store.groups.values()) * 4
    assert summary.static_pairs > 0  # samples clamped at the recording start repeat frame 0


def test_cache_round_trips_to_the_on_the_fly_shift(inputs, registered):
    out, _ = registered
    f = frames_of(inputs["raw"])
    group = open_store(out).group("gt/random")
    frames = group["frames"][:]
    scale = group["shift"].attrs["scale_factor"]
    for sample in range(len(frames)):
        cached_shift, cached_depth = read_pairs(group, sample)
        i, j = frames[sample, :-1], frames[sample, 1:]
        T = relative_camera_motion(torch.from_numpy(f["E"]), torch.from_numpy(f["gt"][i]), torch.from_numpy(f["gt"][j]))
        shift, z = compute_shift(torch.from_numpy(f["depth"][i]), T, torch.from_numpy(f["K"]))
        shift, z = shift.numpy(), z.numpy()
        np.testing.assert_array_equal(np.isnan(cached_shift), np.isnan(shift))
        assert np.nanmax(np.abs(cached_shift - shift)) <= scale / 2 + 1e-4  # 1/128 px at 320x240 (+ float32 noise)
        assert np.abs(cached_depth - z).max() <= 0.0005 + 1e-6  # 0.5 mm


def test_cached_registration_reproduces_the_target_frame(inputs, registered):
    """The acceptance check of test_registration, through the cache: frame 5 -> 10 with ground truth."""
    out, _ = registered
    f = frames_of(inputs["raw"])
    group = open_store(out).group("gt/regular")
    sample = int(np.flatnonzero(group["frames"][:, -1] == 10)[0])
    shift, z = read_pairs(group, sample)
    warped = warp(torch.from_numpy(z[:, None]), torch.from_numpy(shift), torch.from_numpy(z), fill=0.0)[:, 0].numpy()
    target = f["depth"][group["frames"][sample, 1:]]
    covisible = (warped > 0) & (target > 0)
    assert covisible.mean() > 0.4
    assert (np.abs(warped - target)[covisible] < 0.01).mean() >= 0.95


def test_wheel_and_ground_truth_registrations_differ(registered):
    out, _ = registered
    store = open_store(out)
    wheel, gt = (store.group(f"{s}/random")["shift"][:] for s in ("wheel", "gt"))
    assert not np.array_equal(wheel, gt)  # the wheel odometry of the field preset drifts and slips


def test_fixed_point_error_bound_and_why_not_float16():
    rng = np.random.default_rng(0)
    shift = rng.uniform(-256, 256, size=(200_000, 2))
    shift[rng.random(200_000) < 0.1] = np.nan
    for width, height in [(640, 480), (704, 416), (320, 240), (1280, 720)]:
        scale = shift_scale(width, height)
        inside = np.clip(shift, -(width - 0.5), width - 0.5)
        back = decode_shift(encode_shift(inside, scale), scale)
        np.testing.assert_array_equal(np.isnan(back), np.isnan(inside))
        assert np.nanmax(np.abs(back - inside)) <= 0.05  # the bound for |Δ| < 256 px
        assert np.nanmax(np.abs(back - inside)) <= scale / 2 + 1e-9
    # every in-image shift fits, at the largest image the simulator writes
    scale = shift_scale(2048, 2048)
    edge = np.array([[2047.49, -2047.49]])
    np.testing.assert_allclose(decode_shift(encode_shift(edge, scale), scale), edge, atol=scale / 2)
    # float16 cannot meet the bound: it rounds 128-256 px shifts to 0.125 px steps
    assert np.nanmax(np.abs(shift.astype(np.float16).astype(np.float64) - shift)) > 0.06
    # the stage's torch encoder writes exactly what the contract's numpy encoder writes
    t = torch.from_numpy(np.clip(shift, -639.5, 639.5).astype(np.float32)).view(1, 400, 500, 2)
    q, _, _ = _encode(t, torch.ones(1, 400, 500), shift_scale(640, 480))
    np.testing.assert_array_equal(q.numpy(), encode_shift(t.numpy(), shift_scale(640, 480)))
    _, mm, _ = _encode(t[:, :1, :6], torch.tensor([[[0.0, 0.0004, 0.9, 32.768, 40.0, 70.0]]]), 1 / 64)
    np.testing.assert_array_equal(mm.numpy(), [[[0, 1, 900, 32768, 40000, 65535]]])  # as data_schema.encode_depth
    np.testing.assert_array_equal(decode_depth(np.array([0, 1, 65535], np.uint16)), np.float32([0, 0.001, 65.535]))


@pytest.mark.slow
def test_parallel_workers_write_the_same_store(inputs, registered, tmp_path):
    out, _ = registered
    cfg = config(inputs, tmp_path / "par.zarr", sources=["gt"], spacings=["random"], shard_samples=2)
    with ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("forkserver")) as pool:
        register(cfg, StageContext(pool, NullProgress(), workers=2))
    parallel = open_store(tmp_path / "par.zarr").group("gt/random")
    inline = open_store(out).group("gt/random")
    for name in ("shift", "target_depth", "valid_fraction", "frames"):
        np.testing.assert_array_equal(parallel[name][:], inline[name][:])


# ------------------------------------------------------------------------------------------ bad inputs


def copy_raw(inputs: dict[str, Path], tmp_path: Path) -> Path:
    raw = tmp_path / "raw.zarr"
    shutil.copytree(inputs["raw"], raw)
    return raw


def test_all_zero_depth_frame(inputs, tmp_path):
    raw = copy_raw(inputs, tmp_path)
    depth = zarr.open_group(str(raw / REC), mode="r+")["depth"]
    depth[3] = np.zeros(depth.shape[1:], np.uint16)
    cfg = config({**inputs, "raw": raw}, tmp_path / "reg.zarr", sources=["gt"], spacings=["regular"])
    with pytest.raises(
        RegisterError, match=rf"frame 3 of recording {REC} has no depth reading at all \(every pixel is 0\)"
    ):
        register(cfg)
    no_store_left(tmp_path / "reg.zarr")


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda T: T.__setitem__((6, 0, 3), np.nan),
            r"pose source 'gt' of recording field_0000_000: the pose of frame 6 is not a rigid transform: it holds NaN",
        ),
        (
            lambda T: T.__setitem__((6, slice(0, 3), slice(0, 3)), T[6, :3, :3] * 1.05),
            r"frame 6 is not a rigid transform: its rotation is not orthonormal",
        ),
        (
            lambda T: T.__setitem__((6, 3, 0), 0.5),
            r"frame 6 is not a rigid transform: its bottom row is \[0.5, 0.0, 0.0, 1.0\]",
        ),
    ],
)
def test_bad_poses(inputs, tmp_path, edit, message):
    T = np.asarray(zarr.open_group(str(inputs["raw"]), mode="r")[REC]["gt_pose"][:]).copy()
    edit(T)
    poses = write_poses_from_raw(inputs["raw"], tmp_path / "poses.zarr", edit={f"{REC}/gt": T})
    with pytest.raises(RegisterError, match=message):
        register(config({**inputs, "poses": poses}, tmp_path / "reg.zarr"))
    no_store_left(tmp_path / "reg.zarr")


def test_sequence_referencing_a_missing_frame(inputs, tmp_path):
    seqs = tmp_path / "sequences.zarr"
    shutil.copytree(inputs["sequences"], seqs)
    frames = zarr.open_group(str(seqs / "random"), mode="r+")["frames"]
    bad = frames[:]
    bad[2, 1] = 15  # the recording has frames 0..14
    frames[:] = bad
    with pytest.raises(
        RegisterError, match=rf"random: sample 2 references frame 15 of recording {REC}, which has frames 0..14"
    ):
        register(config({**inputs, "sequences": seqs}, tmp_path / "reg.zarr"))


def test_stores_of_different_extract_runs(inputs, tmp_path):
    # sequences drawn from another raw store
    other = write_raw(tmp_path / "other_raw.zarr", recordings=(REC,), frames=15)
    seqs = tmp_path / "other_sequences.zarr"
    draw_sequences(
        SequencesConfig(
            raw=str(other), out=str(seqs), splits=SplitConfig(counts={"train": "rest", "val": 0, "eval": 0})
        )
    )
    with pytest.raises(StoreError, match=r"was made from another extract run .*Re-run `croptrail sequences`"):
        register(config({**inputs, "sequences": seqs}, tmp_path / "reg.zarr"))
    # poses that record another extract run
    poses = write_poses_from_raw(other, tmp_path / "other_poses.zarr")
    with pytest.raises(
        StoreError, match=r"other_poses.zarr was made from another extract run .*Re-run `croptrail refine`"
    ):
        register(config({**inputs, "poses": poses}, tmp_path / "reg.zarr"))
    # poses that record nothing, but whose stamps are another run's: caught by content
    raw = copy_raw(inputs, tmp_path)
    stamps = zarr.open_group(str(raw / REC), mode="r+")["stamp_ns"]
    stamps[:] = stamps[:] + 1
    poses = write_poses_from_raw(raw, tmp_path / "shifted_poses.zarr", record_extract_run=False)
    with pytest.raises(RegisterError, match=r"frame stamps that differ .*provenance mismatch"):
        register(config({**inputs, "poses": poses}, tmp_path / "reg.zarr"))
    no_store_left(tmp_path / "reg.zarr")


def test_pose_source_the_store_lacks(inputs, tmp_path):
    with pytest.raises(
        RegisterError,
        match=r"poses.zarr lacks the pose source 'kiss_icp' for recording field_0000_000; it has: wheel, refined, gt",
    ):
        register(config(inputs, tmp_path / "reg.zarr", sources=["kiss_icp"]))
    with pytest.raises(RegisterError, match=r"has no spacing mode 'jitter'; it has: random, regular"):
        register(config(inputs, tmp_path / "reg.zarr", spacings=["jitter"]))
    with pytest.raises(ValueError, match=r"unknown pose source\(s\) \['odom'\]"):
        config(inputs, tmp_path / "reg.zarr", sources=["odom"])
    if not torch.cuda.is_available():
        with pytest.raises(RegisterError, match=r"device 'cuda' was asked for, but torch sees no CUDA GPU"):
            register(config(inputs, tmp_path / "reg.zarr", device="cuda"))


def test_failed_run_keeps_the_previous_store(inputs, registered, tmp_path):
    out = tmp_path / "reg.zarr"
    register(config(inputs, out, sources=["gt"], spacings=["regular"]))
    before = snapshot(out)
    with pytest.raises(RegisterError):
        register(config(inputs, out, sources=["kiss_icp"]))
    assert snapshot(out) == before


def test_cli(inputs, tmp_path):
    runner = CliRunner()
    out = tmp_path / "reg.zarr"
    args = [
        "register",
        "--raw",
        str(inputs["raw"]),
        "--poses",
        str(inputs["poses"]),
        "--sequences",
        str(inputs["sequences"]),
        "--out",
        str(out),
        "--workers",
        "1",
    ]
    result = runner.invoke(app, [*args, "--sources", "wheel,gt", "--spacings", "regular"])
    assert result.exit_code == 0, result.output
    assert sorted(open_store(out).groups) == ["gt/regular", "wheel/regular"]
    info = runner.invoke(app, ["info", str(out)])
    assert info.exit_code == 0 and "registration store" in info.output and "gt/regular" in info.output
    bad = runner.invoke(app, [*args, "--sources", "kiss_icp"])
    assert bad.exit_code == 2 and "lacks the pose source 'kiss_icp'" in bad.output and "Traceback" not in bad.output
