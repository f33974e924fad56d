"""Cost against size: time per recording and peak memory per process as the data set grows,
with the stores on local disk and on an S3 server (moto's, HTTP on localhost), side by side in one run.

For each size (default 1, 8 and 32 short recordings of small frames) the simulator writes the bags once; then
for each backend ``croptrail extract``, ``refine``, ``sequences`` and ``register`` run as real commands (fresh
processes, ``--workers W``), every store at ``DIR/<size>/...`` or ``s3://bench-<size>/stores/...`` (a bucket
per size: moto lists a prefix by scanning its whole bucket, which real S3 does not). While a command runs, its
whole process tree is sampled every 50 ms (psutil): the peak RSS of the command's main process and the
largest peak of any other process in its tree (a pool worker, the forkserver, kiss-icp's helper) are printed with
the wall time per recording and, on S3, the HTTP requests per recording moto logged, by kind::

    size  backend  stage      s/rec   main MB  worker MB  requests/rec GET g HEAD h LIST l PUT p ...

Target: s/rec and worker MB flat within +-20 % from 1 to 32 recordings (fixed start-up costs, ~imports, weigh on
the smallest size: the ``s/rec`` column includes them; ``marginal s/rec`` between two sizes does not).
Then the Dataset read rate: samples/s of ``SequenceDataset`` (raw + sequences, 2 DataLoader workers) on the
largest size, local vs S3. Target: S3 >= 50 % of local.

    .venv/bin/python benchmarks/bench_scale.py [--sizes 1,8,32] [--duration 1.0] [--width 96 --height 64]
        [--workers 2] [--work DIR] [--backends local,s3]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

BIN = Path(sys.executable).parent
STAGES = ("extract", "refine", "sequences", "register")
S3_ENV = {"AWS_ACCESS_KEY_ID": "bench", "AWS_SECRET_ACCESS_KEY": "bench", "AWS_DEFAULT_REGION": "us-east-1"}


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def start_moto(log: Path | None = None) -> tuple[subprocess.Popen[bytes], str]:
    """moto's S3 server on a free port; with ``log``, its request log (one line per HTTP request) goes there."""
    port = _free_port()
    sink = log.open("wb") if log is not None else subprocess.DEVNULL
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
        stdout=sink,
        stderr=sink,
    )
    for _ in range(300):
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return proc, f"http://127.0.0.1:{port}"
        except OSError:
            time.sleep(0.1)
    proc.kill()
    raise SystemExit("moto's S3 server did not start")


class TreeSampler:
    """Peak RSS of a process and, separately, of every other process in its tree, sampled in a thread."""

    def __init__(self, pid: int, every_s: float = 0.05):
        self.pid, self.every_s = pid, every_s
        self.main_peak = 0
        self.other_peak: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            root = psutil.Process(self.pid)
        except psutil.NoSuchProcess:
            return
        while not self._stop.is_set():
            try:
                self.main_peak = max(self.main_peak, root.memory_info().rss)
                for child in root.children(recursive=True):
                    try:
                        rss = child.memory_info().rss
                    except psutil.NoSuchProcess:
                        continue
                    self.other_peak[child.pid] = max(self.other_peak.get(child.pid, 0), rss)
            except psutil.NoSuchProcess:
                return
            self._stop.wait(self.every_s)

    def stop(self) -> tuple[int, int]:
        self._stop.set()
        self._thread.join()
        return self.main_peak, max(self.other_peak.values(), default=0)


def count_requests(log: Path, start: int) -> dict[str, int]:
    """HTTP requests moto logged after byte ``start`` of its log, by kind (a list is a GET with list-type)."""
    kinds: dict[str, int] = {}
    with log.open("rb") as f:
        f.seek(start)
        for line in f.read().decode(errors="replace").splitlines():
            match = re.search(r'"(GET|PUT|POST|HEAD|DELETE) (\S+)', line)
            if match:
                kind = "LIST" if "list-type" in match.group(2) else match.group(1)
                kinds[kind] = kinds.get(kind, 0) + 1
    return kinds


def run_stage(args: list[str], env: dict[str, str]) -> tuple[float, int, int]:
    """Run one croptrail command; (seconds, main peak bytes, largest other-process peak bytes)."""
    started = time.perf_counter()
    proc = subprocess.Popen([str(BIN / "croptrail"), *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    sampler = TreeSampler(proc.pid)
    out, err = proc.communicate()
    seconds = time.perf_counter() - started
    main, other = sampler.stop()
    if proc.returncode != 0:
        raise SystemExit(f"croptrail {' '.join(args)} failed ({proc.returncode}):\n{err.decode()[-3000:]}")
    return seconds, main, other


def stage_args(stage: str, base: str, bags: Path, report: Path, workers: int) -> list[str]:
    s = {k: f"{base}/{k}.zarr" for k in ("raw", "poses", "sequences", "registration")}
    common = ["--workers", str(workers), "--json", "--params", str(report.parents[2] / "params.yaml")]
    return (
        {
            "extract": ["extract", str(bags), "--out", s["raw"]],
            "refine": ["refine", "--raw", s["raw"], "--out", s["poses"], "--report", str(report)],
            "sequences": ["sequences", "--raw", s["raw"], "--out", s["sequences"]],
            "register": [
                "register",
                "--raw",
                s["raw"],
                "--poses",
                s["poses"],
                "--sequences",
                s["sequences"],
                "--out",
                s["registration"],
            ],
        }[stage]
        + ([] if stage == "sequences" else common[:2])
        + common[2:]
    )


#: Every sample in the train split (one recording cannot be split by recording); the other sections as params.yaml.
PARAMS = {"sequences": {"splits": {"by": "recording", "counts": {"train": "rest"}}}}


def dataset_rate(raw: str, sequences: str, env: dict[str, str], seconds: float = 10.0) -> float:
    """Samples/s of SequenceDataset (raw + sequences, all splits' train samples, 2 workers), in a fresh process."""
    code = f"""
import time, torch
from data_schema.dataset import SequenceDataset, SequenceSource
ds = SequenceDataset(SequenceSource(raw={raw!r}, sequences={sequences!r}, spacing="random", split="train"))
loader = torch.utils.data.DataLoader(ds, batch_size=1, num_workers=2, shuffle=True, persistent_workers=True)
n, start = 0, None
while start is None or time.perf_counter() - start < {seconds}:
    for _ in loader:
        n += 1
        if start is None:  # the workers started and opened the stores: time from the first sample on
            start, n = time.perf_counter(), 0
        if time.perf_counter() - start >= {seconds}:
            break
print(n / (time.perf_counter() - start))
"""
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(done.stderr[-3000:])
    return float(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="1,8,32")
    parser.add_argument("--duration", type=float, default=1.0)
    parser.add_argument("--width", type=int, default=96)
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--backends", default="local,s3")
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    backends = args.backends.split(",")
    work = args.work or Path(tempfile.mkdtemp(prefix="croptrail-scale-"))
    moto_log = work / "moto.log"
    work.mkdir(parents=True, exist_ok=True)
    moto, endpoint = start_moto(moto_log) if "s3" in backends else (None, "")
    env = {**os.environ, "COLUMNS": "120", **S3_ENV, "AWS_ENDPOINT_URL": endpoint}
    rows = []
    (work / "params.yaml").write_text(json.dumps(PARAMS))  # JSON is YAML
    try:
        if moto is not None:
            import boto3

            client = boto3.client(
                "s3",
                endpoint_url=endpoint,
                aws_access_key_id="bench",
                aws_secret_access_key="bench",
                region_name="us-east-1",
            )
            for size in sizes:
                client.create_bucket(Bucket=f"bench-{size}")
        print(f"{'size':>4}  {'backend':7}  {'stage':9}  {'s/rec':>6}  {'main MB':>7}  {'worker MB':>9}", flush=True)
        for size in sizes:
            bags = work / f"bags-{size}"
            if not bags.exists():
                run_stage(
                    [
                        "simulate",
                        "--recordings",
                        str(size),
                        "--duration",
                        str(args.duration),
                        "--width",
                        str(args.width),
                        "--height",
                        str(args.height),
                        "--out",
                        str(bags),
                        "--workers",
                        str(args.workers),
                    ],
                    env,
                )
            for backend in backends:
                base = f"s3://bench-{size}/stores" if backend == "s3" else str(work / backend / str(size))
                for stage in STAGES:
                    logged = moto_log.stat().st_size if backend == "s3" else 0
                    seconds, main_peak, other_peak = run_stage(
                        stage_args(stage, base, bags, work / "reports" / backend / str(size), args.workers), env
                    )
                    requests = count_requests(moto_log, logged) if backend == "s3" else {}
                    row = {
                        "size": size,
                        "backend": backend,
                        "stage": stage,
                        "seconds": seconds,
                        "s_per_recording": seconds / size,
                        "main_mb": main_peak / 1e6,
                        "worker_mb": other_peak / 1e6,
                        "requests": requests,
                    }
                    rows.append(row)
                    print(
                        f"{size:>4}  {backend:7}  {stage:9}  {row['s_per_recording']:6.2f}  {row['main_mb']:7.0f}  "
                        f"{row['worker_mb']:9.0f}"
                        + (
                            "  requests/rec " + " ".join(f"{k} {v / size:.0f}" for k, v in sorted(requests.items()))
                            if requests
                            else ""
                        ),
                        flush=True,
                    )
        if len(sizes) > 1:
            pairs = list(zip(sizes, sizes[1:], strict=False))
            print("\nmarginal s/rec between sizes (start-up costs cancel): " + ", ".join(f"{a}->{b}" for a, b in pairs))
            for backend in backends:
                for stage in STAGES:
                    by_size = {r["size"]: r["seconds"] for r in rows if (r["backend"], r["stage"]) == (backend, stage)}
                    marginal = [(by_size[b] - by_size[a]) / (b - a) for a, b in pairs]
                    print(f"  {backend:7} {stage:9} " + "  ".join(f"{m:6.2f}" for m in marginal))
        biggest = sizes[-1]
        rates = {}
        for backend in backends:
            base = f"s3://bench-{biggest}/stores" if backend == "s3" else str(work / backend / str(biggest))
            rates[backend] = dataset_rate(f"{base}/raw.zarr", f"{base}/sequences.zarr", env)
        print(
            f"\nDataset read rate ({biggest} recordings, 2 DataLoader workers): "
            + ", ".join(f"{b} {r:.1f} samples/s" for b, r in rates.items())
        )
        if "local" in rates and "s3" in rates:
            print(f"  s3 / local = {rates['s3'] / rates['local']:.2f} (target >= 0.50)")
        if args.json is not None:
            args.json.write_text(json.dumps({"rows": rows, "dataset_rate": rates}, indent=1))
    finally:
        if moto is not None:
            moto.terminate()
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
