"""Checksummed chunks: crc32c in every array, ``croptrail info --verify``, corrupted chunks
named by the readers stages use, and a small version of ``benchmarks/drill_corrupt.py``."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from conftest import no_store_left, write_raw, write_sequences
from typer.testing import CliRunner
from zarr.codecs import ZstdCodec

from data_schema import open_store
from data_schema.dataset import SequenceDataset, SequenceSource
from data_schema.errors import CorruptedChunkError
from data_schema.storage.verify import is_checksum_error, verify_store
from data_schema.store import read
from pipeline.cli import app

ROOT = Path(__file__).resolve().parents[1]
SHARD = 2  # frames per shard of the stores here: several shard files per image array


@pytest.fixture
def raw(tmp_path: Path) -> Path:
    return write_raw(tmp_path / "raw.zarr", frames=5, shard_frames=SHARD)


def flip_in_chunk(store: Path, array: str, frame: int) -> Path:
    """Flip one byte in the middle of frame ``frame``'s chunk inside its shard (found through the shard index)."""
    ndim = len(zarr.open_array(str(store / "rec0" / array), mode="r").shape)
    path = store / "rec0" / array / "c" / str(frame // SHARD) / Path(*["0"] * (ndim - 1))
    data = bytearray(path.read_bytes())
    index = np.frombuffer(bytes(data[-(16 * SHARD + 4) : -4]), "<u8").reshape(SHARD, 2)
    start, length = (int(v) for v in index[frame % SHARD])
    data[start + length // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    return path


def flip_at(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def verify_cli(store: Path, *flags: str):
    return CliRunner().invoke(app, ["info", "--verify", *flags, str(store)], env={"COLUMNS": "200"})


def test_every_array_carries_chunk_and_index_checksums(raw):
    rgb = json.loads((raw / "rec0" / "rgb" / "zarr.json").read_text())["codecs"]
    assert [c["name"] for c in rgb] == ["sharding_indexed"]
    sharding = rgb[0]["configuration"]
    assert [c["name"] for c in sharding["codecs"]] == ["bytes", "zstd", "crc32c"]
    assert [c["name"] for c in sharding["index_codecs"]] == ["bytes", "crc32c"]
    stamps = json.loads((raw / "rec0" / "stamp_ns" / "zarr.json").read_text())["codecs"]
    assert [c["name"] for c in stamps] == ["bytes", "zstd", "crc32c"]


def test_verify_passes_a_sound_store(raw):
    result = verify_cli(raw)
    assert result.exit_code == 0, result.output
    assert "no corrupted chunk" in result.stdout
    report = json.loads(verify_cli(raw, "--json").stdout)["verify"]
    assert report["ok"] and report["corrupted"] == 0 and report["unchecksummed_arrays"] == []
    # rgb, depth, label: 3 shards each; 5 unsharded arrays of one chunk
    assert (report["files_expected"], report["files_present"]) == (3 * 3 + 5, 3 * 3 + 5)
    assert report["chunks_decoded"] == 5 + 5 + 5 + 5


def test_verify_names_a_corrupted_chunk_and_a_broken_shard_index(raw):
    flip_in_chunk(raw, "rgb", 3)
    flip_at(raw / "rec0" / "depth" / "c" / "0" / "0" / "0", -8)  # inside the index, before its crc32c
    result = verify_cli(raw, "--json")
    assert result.exit_code == 2, result.output
    report = json.loads(result.stdout)["verify"]
    assert report["corrupt"] == [
        {"array": "rec0/rgb", "chunk": [3, 0, 0, 0], "file": "rec0/rgb/c/1/0/0/0", "reason": "checksum mismatch"},
        {
            "array": "rec0/depth",
            "chunk": None,
            "file": "rec0/depth/c/0/0/0",
            "reason": "shard index checksum mismatch",
        },
    ]
    err = result.stderr.strip().splitlines()[-1]  # after the progress bar
    assert err.startswith("error: ") and "2 corrupted" in err and "croptrail extract" in err
    text = verify_cli(raw)
    assert text.exit_code == 2
    assert "rec0/rgb/c/1/0/0/0" in text.stdout and " 3,0,0,0 " in text.stdout and "rec0/depth/c/0/0/0" in text.stdout
    narrow = CliRunner().invoke(app, ["info", "--verify", str(raw)], env={"COLUMNS": "80"})
    assert narrow.exit_code == 2 and "rec0/depth/c/0/0/0" in narrow.stdout  # file names are never cut
    assert max(len(line) for line in narrow.stdout.splitlines()) <= 80


def test_empty_and_truncated_files_are_corrupt_a_missing_one_is_not(raw):
    (raw / "rec0" / "rgb" / "c" / "2" / "0" / "0" / "0").write_bytes(b"")  # zarr would read fill values from it
    truncated = raw / "rec0" / "rgb" / "c" / "0" / "0" / "0" / "0"
    truncated.write_bytes(truncated.read_bytes()[:-30])  # the index is at the end
    (raw / "rec0" / "depth" / "c" / "1" / "0" / "0").unlink()  # legal: a shard of fill values is never written
    report = verify_store(open_store(raw))
    assert [(c.file, c.chunk) for c in report.corrupt] == [("rec0/rgb/c/0/0/0/0", None), ("rec0/rgb/c/2/0/0/0", None)]
    assert "index checksum" in report.corrupt[0].reason and "empty file" in report.corrupt[1].reason
    assert report.files_present == report.files_expected - 1


def test_a_store_written_without_checksums_opens_and_is_flagged(raw):
    rgb = zarr.open_array(str(raw / "rec0" / "rgb"), mode="r")
    data, attrs = rgb[...], rgb.attrs.asdict()
    old = zarr.open_group(str(raw / "rec0"), mode="r+").create_array(
        "rgb",
        shape=data.shape,
        dtype=data.dtype,
        chunks=rgb.chunks,
        shards=rgb.shards,
        compressors=ZstdCodec(level=1),  # what croptrail wrote before the checksums
        dimension_names=list(rgb.metadata.dimension_names),
        overwrite=True,
    )
    old[...] = data
    old.attrs.update(attrs)
    result = verify_cli(raw)
    assert result.exit_code == 0, result.output
    assert "without chunk checksums" in " ".join(result.stdout.split()) and "rec0/rgb" in result.stdout
    assert verify_store(open_store(raw)).unchecksummed == ["rec0/rgb"]


def test_the_dataset_names_the_corrupted_chunk(raw, tmp_path):
    sequences = write_sequences(tmp_path / "sequences.zarr")  # train sample 0: frames 0, 1, 2 of rec0
    flip_in_chunk(raw, "rgb", 1)
    dataset = SequenceDataset(SequenceSource(str(raw), str(sequences), split="train"))
    with pytest.raises(CorruptedChunkError) as caught:
        dataset[0]
    message = str(caught.value)
    for fragment in (
        str(raw),
        "array 'rec0/rgb' chunk (1, 0, 0, 0)",
        "file rec0/rgb/c/0/0/0/0",
        f"croptrail info --verify {raw}",
        "re-run `croptrail extract`",
    ):
        assert fragment in message, message


def test_a_stage_meeting_a_corrupted_chunk_fails_cleanly_and_writes_nothing(raw, tmp_path):
    flip_at(raw / "rec0" / "labeled" / "c" / "0", 0)  # unsharded: one chunk, zstd + crc32c
    out = tmp_path / "sequences.zarr"
    result = CliRunner().invoke(app, ["sequences", "--raw", str(raw), "--out", str(out)])
    assert result.exit_code == 2, result.output
    err = result.stderr.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in result.output
    assert "array 'rec0/labeled' chunk (0,) (file rec0/labeled/c/0)" in err and "croptrail info --verify" in err
    no_store_left(out)


def test_only_the_checksum_error_is_translated():
    class Failing:
        def __getitem__(self, selection):
            raise ValueError("some other problem")

    with pytest.raises(ValueError, match="some other problem"):
        read(Failing())
    assert not is_checksum_error(ValueError("some other problem"))


@pytest.mark.slow
def test_the_drill_finds_every_corruption(tmp_path):
    spec = importlib.util.spec_from_file_location("drill_corrupt", ROOT / "benchmarks" / "drill_corrupt.py")
    assert spec is not None and spec.loader is not None
    drill = importlib.util.module_from_spec(spec)
    sys.modules["drill_corrupt"] = drill  # dataclasses look their module up
    spec.loader.exec_module(drill)
    store = write_raw(tmp_path / "raw.zarr", recordings=("rec0", "rec1"), frames=6, shard_frames=SHARD)
    outcomes = drill.drill(store, 6, seed=1)
    assert len(outcomes) == 6
    assert [o.target.key for o in outcomes if not (o.verify_found and o.read_raised)] == []
    assert verify_store(open_store(store)).ok  # every file restored
