"""A real S3 protocol server for the tests: moto's server mode (HTTP on localhost), one process per session.

``s3_server`` starts it (``python -m moto.server``) and yields its endpoint; ``s3_bucket`` sets the environment a
user would (``AWS_ENDPOINT_URL``, keys, region) for this test and every process it starts, and yields the URL of a
fresh bucket. croptrail's code sees nothing but the standard AWS variables.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator

import pytest

S3_ENV = {
    "AWS_ACCESS_KEY_ID": "croptrail-test",
    "AWS_SECRET_ACCESS_KEY": "croptrail-test",
    "AWS_DEFAULT_REGION": "us-east-1",
}


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture(scope="session")
def s3_server() -> Iterator[str]:
    """The endpoint (``http://127.0.0.1:PORT``) of a moto S3 server running for the whole session."""
    pytest.importorskip("moto.server", reason="moto[server] is a dev dependency")
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 30
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                raise RuntimeError("moto's S3 server did not start") from None
            time.sleep(0.1)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def s3_environment(endpoint: str) -> dict[str, str]:
    """The variables a user sets to point croptrail at an S3-compatible server."""
    return {**S3_ENV, "AWS_ENDPOINT_URL": endpoint}


def make_bucket(endpoint: str, name: str | None = None) -> str:
    """Create a bucket on the server; returns its ``s3://`` URL."""
    import boto3

    bucket = name or f"ct-{uuid.uuid4().hex[:12]}"
    client = boto3.client(
        "s3",
        endpoint_url=endpoint,
        **{k.lower(): v for k, v in S3_ENV.items() if "KEY" in k},
        region_name=S3_ENV["AWS_DEFAULT_REGION"],
    )
    client.create_bucket(Bucket=bucket)
    return f"s3://{bucket}"


@pytest.fixture
def s3_bucket(s3_server: str, monkeypatch: pytest.MonkeyPatch) -> str:
    """A fresh bucket's URL, with the AWS variables set for this test and the processes it starts."""
    for key, value in s3_environment(s3_server).items():
        monkeypatch.setenv(key, value)
    for key in ("AWS_PROFILE", "AWS_SESSION_TOKEN"):
        monkeypatch.delenv(key, raising=False)
    return make_bucket(s3_server)
