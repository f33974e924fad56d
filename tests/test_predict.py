"""croptrail predict on tiny trained models: the streaming run writes a valid predictions store (xarray reads it, stamps
are the raw stamps), streaming Δ is the registration cache's, sequence mode equals evaluate's label maps exactly,
bags go through temporaries that are removed also on error, and every bad input is refused with nothing written."""

from __future__ import annotations

import importlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import xarray as xr
from train_helpers import SIZE, build_stores, tiny_config
from typer.testing import CliRunner

from data_schema.dataset import SequenceDataset, SequenceSource
from data_schema.errors import StoreError
from data_schema.poses import PosesStore
from data_schema.predictions import PredictionsStore, decode_confidence, encode_confidence
from data_schema.provenance import raw_fingerprint
from data_schema.raw import RawStore
from data_schema.registration import RegistrationStore
from data_schema.sequences import SequencesStore
from data_schema.store import read
from models.trained import ToNetworkSize, TrainedModelError
from pipeline.cli import app
from pipeline.predict_bag import predict_on_bag
from stages.evaluate import EvaluateConfig
from stages.evaluate import run as evaluate
from stages.extract import ExtractConfig, ExtractError
from stages.extract import run as extract
from stages.predict import PredictConfig, PredictError, predict_samples, run
from stages.train import run as train

ST, UNET = "st-atte-random-refined", "unet-random"


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("predict")
    stores = build_stores(base / "stores")
    for name in (ST, UNET):
        train(tiny_config(stores, base / "checkpoints" / name / "seed0", name, epochs=1, max_train_batches=1))
    return {**stores, "checkpoints": base / "checkpoints", "base": base, "bags": base / "stores" / "bags"}


def folder(setup: dict[str, Path], name: str = ST) -> str:
    return str(setup["checkpoints"] / name / "seed0")


def config(setup: dict[str, Path], out: Path, **kwargs: object) -> PredictConfig:
    values: dict[str, object] = {
        "model": folder(setup),
        "raw": str(setup["raw"]),
        "poses": str(setup["poses"]),
        "out": str(out),
        "device": "cpu",
    }
    values.update(kwargs)
    return PredictConfig.model_validate(values)


@pytest.fixture(scope="module")
def streamed(setup: dict[str, Path]):
    out = setup["base"] / "predictions.zarr"
    return out, run(config(setup, out))


# ------------------------------------------------------------------------------------------------ streaming
@pytest.mark.slow
def test_streaming_writes_a_valid_store_with_the_raw_stamps(setup, streamed) -> None:
    out, summary = streamed
    raw = RawStore.open(setup["raw"])
    store = PredictionsStore.open(out)
    assert store.names == raw.names and summary.frames == sum(r.frames for r in raw.recordings())
    assert summary.pose_source == "refined" and summary.size == SIZE and summary.frames_per_second > 0
    for recording in raw.recordings():
        pred = store.recording(recording.name)
        assert np.array_equal(read(pred.stamp_ns), read(recording.stamp_ns))  # every frame, in time order
        label, confidence = read(pred.label), read(pred.confidence)
        assert label.shape == confidence.shape == (recording.frames, SIZE[1], SIZE[0])
        assert label.max() < 3 and confidence.min() >= 255 // 3  # argmax of 3 classes: max softmax >= 1/3
        a = pred.attrs
        assert (a.class_names, a.image_size, a.frames, a.pose_source) == (
            ["background", "crop", "weed"],
            list(SIZE),
            recording.frames,
            "refined",
        )
        assert a.source_size == [128, 96] and a.invalid_pairs == 0
        assert np.allclose(pred.probability(0), decode_confidence(confidence[0]))
    model = store.model
    assert (model.name, model.experiment, model.preset, model.mode) == ("st-atte", ST, "field", "streaming")
    assert model.folder == folder(setup) and len(model.checkpoint_sha256) == 16 and model.size == list(SIZE)
    assert store.store.provenance["extract_run"] == raw_fingerprint(raw.store)
    assert set(store.store.provenance["inputs"]) == {"raw", "poses"}


def test_the_store_is_readable_by_xarray(setup, streamed) -> None:
    out, _ = streamed
    name = RawStore.open(setup["raw"]).names[0]
    ds = xr.open_zarr(out, group=name, consolidated=False)
    assert ds["label"].dims == ("frame", "y", "x") and ds["confidence"].dims == ("frame", "y", "x")
    assert ds.sizes["frame"] == 15 and ds["stamp_ns"].attrs["units"] == "ns"
    assert np.array_equal(ds["label"].values, read(PredictionsStore.open(out).recording(name).label))


def test_streaming_delta_and_images_are_what_training_read(setup) -> None:
    """Δ computed on the fly from the poses equals the registration cache (as training read it, resized the same
    way), and the streamed images equal the training dataset's."""
    from stages.predict.stream import DeltaSource, network_image

    raw, poses = RawStore.open(setup["raw"]), PosesStore.open(setup["poses"])
    sequences = SequencesStore.open(setup["sequences"])
    group = RegistrationStore.open(setup["registration"]).group("refined", "regular")
    frames, recording_of = read(group.frames), read(group.recording)
    resize = ToNetworkSize(SIZE)
    compared = 0
    for sample in range(len(frames)):
        recording = raw.recording(sequences.recordings[int(recording_of[sample])])
        delta = DeltaSource(
            recording.camera, read(poses.recording(recording.name).trajectory("refined")), SIZE, torch.device("cpu")
        )
        shift, depth = group.read_pairs(sample)
        for pair in range(frames.shape[1] - 1):
            i, j = int(frames[sample, pair]), int(frames[sample, pair + 1])
            if i == j:
                continue  # clamped start: a repeated frame
            cached = resize(
                {
                    "shift": torch.from_numpy(shift[pair : pair + 1]),
                    "target_depth": torch.from_numpy(depth[pair : pair + 1]),
                }
            )
            ours = delta(read(recording.depth, i), i, j)
            torch.testing.assert_close(ours[0], cached["shift"], rtol=0, atol=0, equal_nan=True)
            torch.testing.assert_close(ours[1], cached["target_depth"], rtol=0, atol=0)
            compared += 1
    assert compared >= 10
    dataset = SequenceDataset(SequenceSource(str(setup["raw"]), str(setup["sequences"]), split="eval"), SIZE)
    item = dataset[0]
    last = int(dataset.frames[int(item["sample"])][-1])
    rgb = read(raw.recording(item["recording"]).rgb, slice(last, last + 1))
    assert torch.equal(network_image(rgb, SIZE)[0], item["frames"][-1])


def test_still_models_stream_too_and_odometry_is_not_used(setup, tmp_path) -> None:
    summary = run(config(setup, tmp_path / "p.zarr", model=folder(setup, UNET), poses=None, odometry="gt"))
    assert summary.pose_source is None and any("takes no registration" in w for w in summary.warnings)
    pred = PredictionsStore.open(tmp_path / "p.zarr").recordings()[0]
    assert pred.attrs.pose_source is None and pred.attrs.invalid_pairs is None


@pytest.mark.slow
def test_mcap_and_video_beside_the_store(setup, tmp_path) -> None:
    """The MCAP holds every frame's label map with the source stamps (mcap reader and AnyReader); the video one frame
    per source frame; both written whole."""
    import av
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    out, mcap, video = tmp_path / "p.zarr", tmp_path / "overlay.mcap", tmp_path / "overlay.mp4"
    summary = run(config(setup, out, mcap=str(mcap), video=str(video)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["overlay.mcap", "overlay.mp4", "p.zarr"]
    store = PredictionsStore.open(out)
    stamps = np.concatenate([read(r.stamp_ns) for r in store.recordings()])
    labels = np.concatenate([read(r.label) for r in store.recordings()])
    with mcap.open("rb") as f:
        logged = [m.log_time for _, c, m in make_reader(f).iter_messages() if c.topic.endswith("/label")]
    assert logged == stamps.tolist()
    with AnyReader([mcap]) as reader:
        got = [
            (t, np.asarray(msg.data).reshape(msg.height, msg.width))
            for c, t, raw in reader.messages()
            if c.topic.endswith("/label")
            for msg in [reader.deserialize(raw, c.msgtype)]
        ]
    assert [t for t, _ in got] == stamps.tolist()
    assert all(np.array_equal(label, expected) for (_, label), expected in zip(got, labels, strict=True))
    with av.open(str(video)) as container:
        frames = sum(1 for _ in container.decode(video=0))
    assert frames == summary.frames == len(stamps)


# ----------------------------------------------------------------------------------- sequence mode = evaluate
@pytest.mark.slow
def test_sequence_mode_equals_evaluate_exactly(setup, tmp_path, monkeypatch) -> None:
    evaluate_run = importlib.import_module("stages.evaluate.run")  # the package exports its run function as run

    seen: list[torch.Tensor] = []  # evaluate's label maps and logits, sample by sample
    logits: list[torch.Tensor] = []
    inference = importlib.import_module("models.trained.inference")  # evaluate's batches run through its loop
    original, original_forward = evaluate_run.confusion_matrix, inference.forward

    def recording(pred: torch.Tensor, label: torch.Tensor, k: int) -> torch.Tensor:
        seen.append(pred.clone())
        return original(pred, label, k)

    def forward(*args: object) -> torch.Tensor:
        out = original_forward(*args)
        logits.extend(out.clone())
        return out

    monkeypatch.setattr(inference, "forward", forward)
    monkeypatch.setattr(evaluate_run, "confusion_matrix", recording)
    summary = evaluate(
        EvaluateConfig.model_validate(
            {
                "experiments": [UNET, ST],
                "raw": str(setup["raw"]),
                "sequences": str(setup["sequences"]),
                "registration": str(setup["registration"]),
                "checkpoints": str(setup["checkpoints"]),
                "out": str(tmp_path / "report"),
                "metrics": str(tmp_path / "m.json"),
                "panels": 0,
                "bootstrap": 10,
                "device": "cpu",
            }
        )
    )
    assert list(summary.evaluations) == [f"{UNET}/seed0@random", f"{ST}/seed0@random"]
    start = 0
    for name, ev in zip((UNET, ST), summary.evaluations.values(), strict=True):
        ours = predict_samples(
            folder(setup, name), str(setup["raw"]), str(setup["sequences"]), str(setup["registration"])
        )
        theirs = torch.stack(seen[start : start + len(ours.label)]).numpy()
        probability = torch.softmax(torch.stack(logits[start : start + len(ours.label)]), 1).amax(1).numpy()
        start += len(ours.label)
        assert len(ours.label) == len(ev.images) == 6
        assert np.array_equal(ours.label, theirs.astype(np.uint8)), name  # the same label maps, pixel for pixel
        assert np.array_equal(ours.confidence, encode_confidence(probability)), name  # and the same logits
        assert list(zip(ours.recordings, ours.frames.tolist(), strict=True)) == ev.images
    assert start == len(seen)


# ----------------------------------------------------------------------------------------------------- bags
@pytest.mark.slow
def test_a_bag_is_extracted_to_temporaries_that_are_removed(setup, tmp_path) -> None:
    out = tmp_path / "p.zarr"
    summary = predict_on_bag(config(setup, out, raw=None, poses=None, bag=str(setup["bags"]), odometry="wheel"))
    raw = RawStore.open(setup["raw"])  # extracted from the same bags with the same parameters
    store = PredictionsStore.open(out)
    assert store.names == raw.names and summary.pose_source == "wheel"
    for recording in raw.recordings():
        assert np.array_equal(read(store.recording(recording.name).stamp_ns), read(recording.stamp_ns))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.zarr"]  # no temporary store left
    assert store.store.provenance["inputs"]["bag"]["path"] == str(setup["bags"])


@pytest.mark.slow
def test_a_failure_after_extract_removes_the_temporaries(setup, tmp_path, monkeypatch) -> None:
    composer = importlib.import_module("pipeline.predict_bag")

    def failing_refine(*args: object, **kwargs: object) -> None:
        raise RuntimeError("refine broke")

    monkeypatch.setattr(composer, "refine", failing_refine)
    with pytest.raises(RuntimeError, match="refine broke"):
        predict_on_bag(config(setup, tmp_path / "p.zarr", raw=None, poses=None, bag=str(setup["bags"])))  # refines
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_a_failure_while_streaming_leaves_nothing(setup, tmp_path, monkeypatch) -> None:
    predict_run = importlib.import_module("stages.predict.run")

    def failing(*args: object, **kwargs: object) -> None:
        raise RuntimeError("stream broke")

    monkeypatch.setattr(predict_run, "stream_recording", failing)
    outputs = {"mcap": str(tmp_path / "o.mcap"), "video": str(tmp_path / "o.mp4")}
    with pytest.raises(RuntimeError, match="stream broke"):
        predict_on_bag(
            config(
                setup, tmp_path / "p.zarr", raw=None, poses=None, bag=str(setup["bags"]), odometry="wheel", **outputs
            )
        )
    assert list(tmp_path.iterdir()) == []  # no store, MCAP, video or temporary


def test_a_bag_extract_refuses_raises_its_own_error(setup, tmp_path) -> None:
    bag = tmp_path / "broken.bag"
    bag.write_bytes(b"not a bag at all")
    with pytest.raises(ExtractError) as direct:
        extract(ExtractConfig(inputs=[str(bag)], out=str(tmp_path / "elsewhere" / "raw.zarr")))
    with pytest.raises(ExtractError) as ours:
        predict_on_bag(config(setup, tmp_path / "out" / "p.zarr", raw=None, poses=None, bag=str(bag)))
    assert str(ours.value) == str(direct.value)  # unchanged
    assert not (tmp_path / "out" / "p.zarr").exists() and list((tmp_path / "out").iterdir()) == []


# ----------------------------------------------------------------------------------------------- bad inputs
def test_a_folder_without_model_json_or_with_a_foreign_checkpoint(setup, tmp_path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(TrainedModelError, match=r"model.json is missing.*croptrail train --out"):
        run(config(setup, tmp_path / "p.zarr", model=str(empty)))
    foreign = tmp_path / "foreign"
    shutil.copytree(folder(setup), foreign)
    torch.save({"state_dict": {"encoder.weight": torch.zeros(1)}}, foreign / "best.ckpt")
    with pytest.raises(TrainedModelError, match="no network weights.*not a croptrail checkpoint"):
        run(config(setup, tmp_path / "p.zarr", model=str(foreign)))
    assert not (tmp_path / "p.zarr").exists()


def test_a_recording_the_model_cannot_take(setup, tmp_path) -> None:
    other = tmp_path / "other"
    shutil.copytree(folder(setup), other)
    meta = json.loads((other / "model.json").read_text())
    meta["classes"] = ["background", "fruit"]
    (other / "model.json").write_text(json.dumps(meta))
    with pytest.raises(TrainedModelError, match=r"predicts classes \['background', 'fruit'\].*another data set"):
        run(config(setup, tmp_path / "p.zarr", model=str(other)))
    with pytest.raises(PredictError, match=r"128x96 images, smaller than the network input 256x192.*--size"):
        run(config(setup, tmp_path / "p.zarr", size=(256, 192)))
    with pytest.raises(ValueError, match="multiples of 16"):
        config(setup, tmp_path / "p.zarr", size=(100, 50))
    assert list(tmp_path.iterdir()) == [other]


@pytest.mark.slow
def test_an_st_model_without_a_usable_pose_source(setup, tmp_path) -> None:
    with pytest.raises(PredictError, match=r"'refined' trajectory.*--poses poses.zarr.*--odometry none"):
        run(config(setup, tmp_path / "p.zarr", poses=None))
    assert list(tmp_path.iterdir()) == []
    summary = run(config(setup, tmp_path / "p.zarr", poses=None, odometry="none"))
    assert summary.pose_source == "none" and any("identity Δ" in w for w in summary.warnings)
    assert PredictionsStore.open(tmp_path / "p.zarr").recordings()[0].attrs.pose_source == "none"
    assert run(config(setup, tmp_path / "w.zarr", poses=None, odometry="wheel")).pose_source == "wheel"


def test_an_output_path_that_is_a_foreign_directory(setup, tmp_path) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(StoreError, match="refusing to write a predictions store.*not a croptrail store"):
        run(config(setup, out))
    assert [p.name for p in out.iterdir()] == ["notes.txt"] and sorted(p.name for p in tmp_path.iterdir()) == ["mine"]
    with pytest.raises(StoreError, match="holds a croptrail 'raw' store"):
        run(config(setup, setup["raw"]))


def test_inputs_must_be_raw_or_bag(setup, tmp_path) -> None:
    with pytest.raises(PredictError, match="either as --raw.*or as --bag"):
        run(config(setup, tmp_path / "p.zarr", raw=None, poses=None))
    with pytest.raises(PredictError, match="not both"):
        predict_on_bag(config(setup, tmp_path / "p.zarr", bag=str(setup["bags"])))
    with pytest.raises(PredictError, match="reads stores.*predict --bag"):  # the stage itself takes no bag
        run(config(setup, tmp_path / "p.zarr", raw=None, poses=None, bag=str(setup["bags"])))
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------------------ CLI
@pytest.mark.slow
def test_cli_predict(setup, tmp_path) -> None:
    args = ["predict", "--model", folder(setup), "--raw", str(setup["raw"]), "--poses", str(setup["poses"])]
    result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "p.zarr"), "--device", "cpu"])
    assert result.exit_code == 0, result.output
    assert "frames/s" in result.output and PredictionsStore.open(tmp_path / "p.zarr").names
    result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "q.zarr"), "--size", "100x50"])
    assert result.exit_code == 2 and "multiples of 16" in result.output
    result = CliRunner().invoke(app, ["predict", "--model", folder(setup), "--raw", str(setup["raw"]), "--out", "x"])
    assert result.exit_code == 2 and "--odometry none" in result.output
    assert not (tmp_path / "q.zarr").exists()


# ------------------------------------------------------------------------------- streaming vs sequence mode
@pytest.mark.slow
def test_streaming_against_sequence_mode_on_the_eval_split(setup, tmp_path) -> None:
    """--split eval predicts only the eval recordings; --report scores both modes on the same labelled frames: the
    sequence-mode score is evaluate's, the streaming one is recomputed here from the store, with paired intervals."""
    from models.metrics import confusion_matrix
    from models.trained.scoring import scores

    out, report = tmp_path / "eval.zarr", tmp_path / "modes"
    summary = run(
        config(
            setup,
            out,
            sequences=str(setup["sequences"]),
            split="eval",
            registration=str(setup["registration"]),
            report=str(report),
            bootstrap=200,
        )
    )
    sequences = SequencesStore.open(setup["sequences"])
    code = sequences.split_index("eval")
    group = sequences.spacing("random")
    eval_recordings = {sequences.recordings[int(i)] for i in read(group.recording)[read(group.split) == code]}
    assert {r.name for r in summary.recordings} == eval_recordings
    assert set(PredictionsStore.open(out).names) == eval_recordings

    c = summary.comparison
    assert c is not None and c.split == "eval" and c.sequence_length == 5
    ours = predict_samples(folder(setup), str(setup["raw"]), str(setup["sequences"]), str(setup["registration"]))
    meta = json.loads((Path(folder(setup)) / "model.json").read_text())
    k, weights = len(meta["classes"]), meta["class_weights"]
    store = PredictionsStore.open(out)
    first: dict[tuple[str, int], int] = {}
    for i, image in enumerate(zip(ours.recordings, ours.frames.tolist(), strict=True)):
        first.setdefault(image, i)
    streamed = sum(
        confusion_matrix(
            torch.from_numpy(read(store.recording(name).label)[frame]), torch.from_numpy(ours.target[i]), k
        ).numpy()
        for (name, frame), i in first.items()
    )
    assert c.images == len(first) and c.samples == len(ours.samples)
    assert c.streaming.mean == pytest.approx(float(scores(streamed, weights, c.metric)))
    evaluated = evaluate(
        EvaluateConfig.model_validate(
            {
                "experiments": [ST],
                "raw": str(setup["raw"]),
                "sequences": str(setup["sequences"]),
                "registration": str(setup["registration"]),
                "checkpoints": str(setup["checkpoints"]),
                "out": str(tmp_path / "report"),
                "metrics": str(tmp_path / "m.json"),
                "panels": 0,
                "bootstrap": 100,
                "device": "cpu",
            }
        )
    )
    (ev,) = evaluated.evaluations.values()
    assert c.sequence.mean == pytest.approx(ev.score(c.metric))  # sequence mode is evaluate's number
    assert c.difference.mean == pytest.approx(c.streaming.mean - c.sequence.mean)
    assert c.sequence.lo <= c.sequence.mean <= c.sequence.hi
    written = json.loads((report / "modes.json").read_text())
    assert written["streaming"]["mean"] == pytest.approx(round(100 * c.streaming.mean, 2), abs=0.01)
    assert "streaming − sequence" in (report / "modes.md").read_text()


def test_split_selection_and_report_need_their_stores(setup, tmp_path) -> None:
    with pytest.raises(PredictError, match="pass --sequences too"):
        run(config(setup, tmp_path / "a.zarr", split="eval"))
    with pytest.raises(PredictError, match="no recording"):
        run(config(setup, tmp_path / "b.zarr", recordings=["nope"]))
    with pytest.raises(PredictError, match="compares streaming with the paper's sequence mode"):
        run(config(setup, tmp_path / "c.zarr", report=str(tmp_path / "r")))
    assert not (tmp_path / "a.zarr").exists() and not (tmp_path / "b.zarr").exists()
    assert not (tmp_path / "c.zarr").exists() and not (tmp_path / "r").exists()


@pytest.mark.slow
def test_predict_reads_and_writes_stores_on_s3(setup, streamed, s3_bucket: str) -> None:
    """raw and poses published to the S3 server (copy_store), predictions.zarr written there: the same predictions."""
    from data_schema.store import copy_store, open_store

    raw, poses = f"{s3_bucket}/raw.zarr", f"{s3_bucket}/poses.zarr"
    copy_store(setup["raw"], raw)
    copy_store(setup["poses"], poses)
    out = f"{s3_bucket}/predictions.zarr"
    run(config(setup, out, raw=raw, poses=poses))
    local, remote = open_store(streamed[0]), open_store(out)
    assert remote.commit is not None and sorted(remote.groups) == sorted(local.groups)
    for name, group in local.groups.items():
        for spec in local.spec.arrays:
            if spec.path in group:
                np.testing.assert_array_equal(
                    np.asarray(remote.groups[name][spec.path][...]),
                    np.asarray(group[spec.path][...]),
                    err_msg=spec.path,
                )
