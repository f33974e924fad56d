"""Stores at URLs: written and read on a real S3 protocol server (moto, HTTP on localhost)
and on ``memory://``; the commit protocol of ``data_schema.storage.remote``; the bad inputs of the issue."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import fsspec
import numpy as np
import pytest
import zarr
from conftest import write_raw, write_registration, write_sequences

from data_schema import create_store
from data_schema.errors import StoreError
from data_schema.storage.atomic import Writer
from data_schema.storage.location import normalize
from data_schema.storage.remote import COMMIT_ATTR, read_commit, recover, verify_commit
from data_schema.store import open_store

#: Every test here runs an S3 server (moto, loopback HTTP) or needs one.
pytestmark = pytest.mark.remote

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _fs(url: str):
    fs, path = fsspec.core.url_to_fs(url)
    fs.invalidate_cache()
    return fs, path


def _siblings(url: str) -> list[str]:
    """What lies beside the store under its parent prefix (temporaries, markers)."""
    parent, _, name = url.rpartition("/")
    fs, path = _fs(parent)
    return sorted(p.rpartition("/")[2] for p in fs.ls(path, detail=False) if p.rpartition("/")[2] != name)


def _content(url: str) -> dict[str, bytes]:
    """Every array of a store, decoded, as bytes (equal for equal data wherever it is stored)."""
    store = open_store(url)
    out = {}
    for name, group in store.groups.items():
        for spec in store.spec.arrays:
            if spec.path in group:
                out[f"{name}/{spec.path}"] = np.asarray(group[spec.path][...]).tobytes()
    return out


@pytest.fixture(params=["s3", "memory"])
def store_url(request: pytest.FixtureRequest) -> str:
    if request.param == "s3":
        bucket = request.getfixturevalue("s3_bucket")
        return f"{bucket}/runs/raw.zarr"
    return f"memory://ct-{os.getpid()}-{time.monotonic_ns()}/raw.zarr"


def test_a_store_at_a_url_reads_back_as_on_disk_and_is_committed(store_url: str, tmp_path: Path) -> None:
    write_raw(store_url)
    local = write_raw(tmp_path / "raw.zarr")
    assert _content(store_url) == _content(str(local))
    first = read_commit(store_url)
    assert first is not None and first["objects"] > 0 and first["writer"]["pid"] == os.getpid()
    assert open_store(store_url).commit == first
    assert verify_commit(store_url) == []
    assert _siblings(store_url) == []  # no temporary, no marker left
    write_raw(store_url, recordings=("rec0", "rec1"))  # a rewrite replaces it, with a new commit
    second = read_commit(store_url)
    assert second is not None and second["commit"] != first["commit"]
    assert sorted(open_store(store_url).groups) == ["rec0", "rec1"]
    assert _siblings(store_url) == []


def test_file_urls_are_local_paths(tmp_path: Path) -> None:
    url = f"file://{tmp_path}/raw.zarr"
    write_raw(url)
    assert (tmp_path / "raw.zarr" / "zarr.json").is_file()
    assert open_store(url).commit is None  # on disk the rename commits: no record
    assert normalize(url) == str(tmp_path / "raw.zarr")


def test_a_failed_write_leaves_the_old_store_and_no_temporary(store_url: str) -> None:
    write_raw(store_url)
    before = _content(store_url)
    with pytest.raises(RuntimeError, match="boom"), create_store(store_url, "raw") as writer:
        writer.group("recX", attrs={"K": np.eye(3)})
        raise RuntimeError("boom")
    assert _content(store_url) == before
    assert _siblings(store_url) == []


def test_an_uncommitted_store_is_refused(s3_bucket: str, tmp_path: Path) -> None:
    url = f"{s3_bucket}/raw.zarr"
    write_raw(url)
    fs, path = _fs(url)
    fs.rm_file(f"{path}/zarr.json")  # what a writer killed in the middle of its replace leaves
    with pytest.raises(StoreError, match="not committed.*half-written"):
        open_store(url)
    copied = f"{s3_bucket}/copied/raw.zarr"  # a store uploaded by another tool: no commit record
    fs.put(str(write_raw(tmp_path / "raw.zarr")), _fs(copied)[1], recursive=True)
    with pytest.raises(StoreError, match=f"not committed.*'{COMMIT_ATTR}'.*another tool.*croptrail copy"):
        open_store(copied)
    with pytest.raises(StoreError, match="no store at"):
        open_store(f"{s3_bucket}/nothing/raw.zarr", "raw")


def _dead_writer() -> Writer:
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    return Writer(pid=int(done.stdout), host=Writer.this_process().host, started="then", command="killed")


def _stray_temporary(url: str, *, staged: bool) -> str:
    """A temporary prefix as a writer killed before (staged=False) or during (True) its commit leaves it."""
    parent, _, name = url.rpartition("/")
    tmp = f"{parent}/.{name}.tmp-0badc0de"
    write_raw(tmp, recordings=("fromtmp",))
    fs, tmp_path = _fs(tmp)
    fs.pipe_file(tmp_path + ".writer.json", _dead_writer().to_json().encode())
    root = zarr.open_group(tmp, mode="r+")
    if staged:
        root.attrs[COMMIT_ATTR] = {"commit": "c0ffee", "committed": "then", "writer": {}, "objects": 0, "bytes": 0}
    else:
        del root.attrs[COMMIT_ATTR]
    return tmp


def test_recovery_removes_a_dead_writers_temporary_and_keeps_the_store(s3_bucket: str) -> None:
    url = f"{s3_bucket}/raw.zarr"
    write_raw(url)
    before = _content(url)
    _stray_temporary(url, staged=False)
    notes = recover(url)
    assert len(notes) == 1 and "removed" in notes[0] and "no longer running" in notes[0]
    assert _siblings(url) == [] and _content(url) == before


def test_recovery_finishes_a_commit_that_a_kill_cut_short(s3_bucket: str) -> None:
    url = f"{s3_bucket}/raw.zarr"
    write_raw(url)
    _stray_temporary(url, staged=True)
    fs, path = _fs(url)
    fs.rm_file(f"{path}/zarr.json")  # killed after deleting the old root: the store is uncommitted
    notes = recover(url)
    assert len(notes) == 1 and "finished committing" in notes[0]
    assert list(open_store(url).groups) == ["fromtmp"] and _siblings(url) == []


def test_a_live_writers_temporary_is_kept(s3_bucket: str) -> None:
    url = f"{s3_bucket}/raw.zarr"
    parent, _, name = url.rpartition("/")
    fs, parent_path = _fs(parent)
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        live = Writer(pid=sleeper.pid, host=Writer.this_process().host, started="now", command="sleep")
        fs.pipe_file(f"{parent_path}/.{name}.tmp-0000beef/zarr.json", b"{}")
        fs.pipe_file(f"{parent_path}/.{name}.tmp-0000beef.writer.json", live.to_json().encode())
        notes = recover(url)
        assert len(notes) == 1 and notes[0].startswith("kept") and "still running" in notes[0]
        assert f".{name}.tmp-0000beef" in _siblings(url)
    finally:
        sleeper.kill()


# ------------------------------------------------------------------------ kill -9 while another process reads

WRITER = """
import sys, numpy as np
sys.path.insert(0, {tests!r})
from conftest import write_raw
write_raw({url!r}, recordings=tuple(f"new{{i:02d}}" for i in range(6)), frames=5)
"""

READER = """
import json, os, sys, time
sys.path.insert(0, {tests!r})
from test_remote_stores import digest_of
from data_schema.errors import StoreError
from data_schema.storage.remote import read_commit
from data_schema.store import open_store
url, stop = sys.argv[1], sys.argv[2]
seen = []
while not os.path.exists(stop):
    try:
        store = open_store(url)
        digest = digest_of(store)
        after = read_commit(url)
        same = after is not None and after["commit"] == store.commit["commit"]
        seen.append(digest if same else "changed-while-reading")
    except StoreError as exc:
        seen.append("refused: " + str(exc)[:60])
    except Exception as exc:
        seen.append(f"ERROR {{type(exc).__name__}}: {{exc}}")
    time.sleep(0.02)
print(json.dumps(seen))
"""


def digest_of(store) -> str:
    """A digest of every array of an opened store (also used by the reader process)."""
    import hashlib

    digest = hashlib.sha256()
    for name in sorted(store.groups):
        for spec in store.spec.arrays:
            if spec.path in store.groups[name]:
                digest.update(np.asarray(store.groups[name][spec.path][...]).tobytes())
    return digest.hexdigest()[:16]


def _digest(url: str) -> str:
    return digest_of(open_store(url))


def test_a_reader_sees_the_old_or_the_new_store_while_writers_are_killed(s3_bucket: str, tmp_path: Path) -> None:
    url = f"{s3_bucket}/raw.zarr"
    write_raw(url, recordings=("old0", "old1"))
    old = _digest(url)
    stop = tmp_path / "stop"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    reader = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(READER.format(tests=str(ROOT / "tests"))), url, str(stop)],
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    script = WRITER.format(tests=str(ROOT / "tests"), url=url)
    parent, _, name = url.rpartition("/")
    fs, parent_path = _fs(parent)
    rng = np.random.default_rng(0)
    kills = 0
    for _ in range(2):
        writer = subprocess.Popen([sys.executable, "-c", script], env=env)
        deadline = time.monotonic() + 60
        while not any(".writer.json" in p for p in fs.ls(parent_path, detail=False, refresh=True)):
            assert time.monotonic() < deadline and writer.poll() is None, "the writer never started its temporary"
            time.sleep(0.02)
        time.sleep(float(rng.uniform(0.1, 0.5)))
        if writer.poll() is None:
            os.kill(writer.pid, signal.SIGKILL)
            kills += 1
        writer.wait()
        assert _digest(url) == old  # killed while writing its temporary: the old store is untouched
    assert kills >= 1
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    new = _digest(url)
    time.sleep(0.5)
    stop.touch()
    out, _ = reader.communicate(timeout=60)
    seen = json.loads(out)
    assert new != old and old in seen
    unexpected = [s for s in seen if s not in (old, new, "changed-while-reading") and not s.startswith("refused")]
    assert unexpected == []
    assert _siblings(url) == []  # the last run removed the killed writers' temporaries


# ------------------------------------------------------------------------ the Dataset with DataLoader workers


def test_the_dataset_reads_s3_stores_with_dataloader_workers(s3_bucket: str, tmp_path: Path) -> None:
    import torch

    from data_schema.dataset import SequenceDataset, SequenceSource

    def sources(base: str) -> SequenceSource:
        raw, seq, reg = f"{base}/raw.zarr", f"{base}/sequences.zarr", f"{base}/registration.zarr"
        write_raw(raw)
        write_sequences(seq)
        write_registration(reg)
        return SequenceSource(
            raw=raw, sequences=seq, registration=reg, spacing="regular", split="train", pose_source="wheel"
        )

    remote = SequenceDataset(sources(f"{s3_bucket}/d"), size=(32, 24))
    local = SequenceDataset(sources(str(tmp_path)), size=(32, 24))
    assert len(remote) == len(local) > 0
    loader = torch.utils.data.DataLoader(remote, batch_size=1, num_workers=2, multiprocessing_context="spawn")
    for i, batch in enumerate(loader):
        expected = local[i]
        for key in ("frames", "label", "shift", "target_depth"):
            assert torch.equal(torch.nan_to_num(batch[key][0]), torch.nan_to_num(expected[key])), key


# ------------------------------------------------------------------------ bad inputs (the CLI, fresh processes)


def _croptrail(args: list[str], env: dict[str, str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(BIN / "croptrail"), *args],
        env={**env, "COLUMNS": "200"},
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
    )


def _without_aws(env: dict[str, str]) -> dict[str, str]:
    return {k: v for k, v in env.items() if not k.startswith("AWS_")}


def test_a_missing_bucket_is_named_before_any_work(s3_bucket: str, tmp_path: Path) -> None:
    (tmp_path / "bags").mkdir()  # no bag is read: the URL is checked first
    for args in (
        ["info", "s3://no-such-bucket-ct/raw.zarr"],
        ["extract", "bags", "--out", "s3://no-such-bucket-ct/raw.zarr"],
        ["sequences", "--raw", "s3://no-such-bucket-ct/raw.zarr", "--out", f"{s3_bucket}/sequences.zarr"],
    ):
        done = _croptrail(args, dict(os.environ), tmp_path)
        assert done.returncode == 2, done.stderr
        assert (
            "s3://no-such-bucket-ct/raw.zarr" in done.stderr
            and "bucket 'no-such-bucket-ct' does not exist" in done.stderr
        )
    assert _fs(s3_bucket)[0].find(_fs(s3_bucket)[1]) == []  # nothing was written


def test_missing_credentials_and_an_unreachable_endpoint_say_what_to_set(s3_server: str, tmp_path: Path) -> None:
    bare = {
        **_without_aws(dict(os.environ)),
        "AWS_ENDPOINT_URL": s3_server,
        "AWS_SHARED_CREDENTIALS_FILE": str(tmp_path / "none"),
        "AWS_CONFIG_FILE": str(tmp_path / "none"),
        "AWS_EC2_METADATA_DISABLED": "true",
    }
    done = _croptrail(["info", "s3://bucket/raw.zarr"], bare, tmp_path)
    assert done.returncode == 2 and "no credentials" in done.stderr and "AWS_ACCESS_KEY_ID" in done.stderr, done.stderr
    from s3_server import S3_ENV

    unreachable = {**_without_aws(dict(os.environ)), **S3_ENV, "AWS_ENDPOINT_URL": "http://127.0.0.1:9"}
    started = time.monotonic()
    done = _croptrail(["info", "s3://bucket/raw.zarr"], unreachable, tmp_path)
    assert done.returncode == 2 and "cannot reach the storage endpoint" in done.stderr, done.stderr
    assert "AWS_ENDPOINT_URL=http://127.0.0.1:9" in done.stderr
    assert time.monotonic() - started < 60


def test_a_scheme_without_its_package_names_the_package(tmp_path: Path) -> None:
    pytest.importorskip("fsspec")
    if any(__import__("importlib").util.find_spec(m) for m in ("gcsfs",)):
        pytest.skip("gcsfs is installed here")
    done = _croptrail(["info", "gs://bucket/raw.zarr"], dict(os.environ), tmp_path)
    assert done.returncode == 2 and "gcsfs" in done.stderr and "pip install gcsfs" in done.stderr, done.stderr


def test_urls_where_a_stage_writes_local_files_are_refused(tmp_path: Path) -> None:
    done = _croptrail(["extract", "s3://bucket/bags", "--out", str(tmp_path / "raw.zarr")], dict(os.environ), tmp_path)
    assert done.returncode == 2 and "bag inputs are read from local files" in done.stderr, done.stderr
    done = _croptrail(
        ["train", "--raw", str(tmp_path / "r"), "--sequences", str(tmp_path / "s"), "--out", "s3://bucket/ckpt"],
        dict(os.environ),
        tmp_path,
    )
    assert done.returncode == 2 and "--out = s3://bucket/ckpt" in done.stderr and "Give a local path" in done.stderr


def test_info_verify_checks_a_remote_store_against_its_commit_record(s3_bucket: str, tmp_path: Path) -> None:
    url = f"{s3_bucket}/raw.zarr"
    write_raw(url)
    done = _croptrail(["info", url, "--verify"], dict(os.environ), tmp_path)
    assert done.returncode == 0 and "checked against the commit record" in done.stdout, done.stderr
    fs, path = _fs(url)
    shard = next(p for p in fs.find(path) if "/rgb/c/" in p)
    fs.rm_file(shard)  # an object removed after the commit: zarr would read fill values there
    done = _croptrail(["info", url, "--verify"], dict(os.environ), tmp_path)
    assert done.returncode == 2 and "differ from its commit record" in done.stderr, done.stdout + done.stderr


def _interrupt_a_remote_extract(s3_bucket: str, bag: Path, tmp_path: Path, delay_s: float) -> None:
    """Ctrl-C (SIGINT to the process group) ``delay_s`` after extract's writer marker appeared beside an existing
    remote store: exit 130 with one ``interrupted`` line, nothing left beside the store, and the store either as it
    was or (the signal came during the commit, which finishes first) the complete new one."""
    url = f"{s3_bucket}/raw.zarr"
    write_raw(url)
    before = _content(url)
    parent, _, _ = url.rpartition("/")
    fs, parent_path = _fs(parent)
    proc = subprocess.Popen(
        [str(BIN / "croptrail"), "extract", str(bag), "--out", url, "--workers", "1"],
        env={**os.environ, "COLUMNS": "200"},
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    deadline = time.monotonic() + 120  # a loaded machine starts Python slowly; what is asserted does not change
    while not any(".writer.json" in p for p in fs.ls(parent_path, detail=False, refresh=True)):
        assert proc.poll() is None and time.monotonic() < deadline, "extract never began its write"
        time.sleep(0.01)
    time.sleep(delay_s)
    if proc.poll() is not None:  # finished before the signal: a complete new store, nothing beside it
        assert proc.returncode == 0 and _siblings(url) == [] and read_commit(url) is not None
        return
    os.killpg(proc.pid, signal.SIGINT)  # a terminal's Ctrl-C: the whole process group
    _, err = proc.communicate(timeout=120)
    # The signal came as the finished command was exiting, after its Ctrl-C handling ended: Python then exits 0, or
    # dies of the SIGINT (-2) on its way out. Either way the command had committed: its store is complete.
    if proc.returncode in (0, -signal.SIGINT):
        assert not any(line.startswith("interrupted") for line in err.splitlines()), err
        assert _siblings(url) == [] and read_commit(url) is not None and _content(url) != before, (delay_s, err)
        return
    assert proc.returncode == 130, err
    lines = [line for line in err.splitlines() if line.startswith("interrupted")]
    assert len(lines) == 1, err
    assert _siblings(url) == [], (delay_s, err)
    if f"kept {url} as it was" in lines[0]:
        assert _content(url) == before
    else:  # the signal came during the commit, which finishes first (held): the new store, complete
        assert "no output was being written" in lines[0], err
        assert _content(url) != before and read_commit(url) is not None


def test_ctrl_c_during_a_remote_write_removes_its_prefix_and_says_so(
    s3_bucket: str, simulated_bag, tmp_path: Path
) -> None:
    _interrupt_a_remote_extract(s3_bucket, simulated_bag("ros1"), tmp_path, 0.0)


@pytest.mark.parametrize("delay_s", [0.0, 0.02, 0.1, 0.3, 0.7, 1.5, 3.0])
def test_interrupts_at_many_moments_of_a_remote_write_leave_nothing_behind(
    s3_bucket: str, simulated_bag, tmp_path: Path, delay_s: float
) -> None:
    """The drill: the moment right after the marker (where a signal used to leave the marker behind, without its
    prefix), during the groups' writes, and during or after the commit."""
    _interrupt_a_remote_extract(s3_bucket, simulated_bag("ros1"), tmp_path, delay_s)


def test_croptrail_copy_publishes_a_local_store_and_fetches_it_back(s3_bucket: str, tmp_path: Path) -> None:
    local = write_raw(tmp_path / "raw.zarr")
    url = f"{s3_bucket}/published/raw.zarr"
    done = _croptrail(["copy", str(local), url, "--json"], dict(os.environ), tmp_path)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["out"] == url and summary["kind"] == "raw" and summary["groups"] == 1
    assert _content(url) == _content(str(local)) and read_commit(url) is not None
    assert open_store(url).provenance == open_store(str(local)).provenance  # kept, not a new run's
    back = tmp_path / "back" / "raw.zarr"
    done = _croptrail(["copy", url, str(back)], dict(os.environ), tmp_path)
    assert done.returncode == 0 and "copied the raw store" in done.stdout, done.stderr
    assert _content(str(back)) == _content(str(local))
    done = _croptrail(["copy", str(tmp_path / "nothing.zarr"), f"{s3_bucket}/x.zarr"], dict(os.environ), tmp_path)
    assert done.returncode == 2 and "no store at" in done.stderr
    assert _fs(f"{s3_bucket}/x.zarr")[0].find(_fs(f"{s3_bucket}/x.zarr")[1]) == []
