"""Where a store lives: a local path or an fsspec URL (``s3://``, ``gs://``, ``memory://``, ``file://``).

Stores are addressed by plain strings everywhere (configs, jobs, the Dataset), so that they pickle into worker
processes and a URL is never mangled by ``Path`` (which collapses ``s3://b`` to ``s3:/b``). ``file://`` URLs are
local paths and are turned into paths here, so that on disk the ``os.replace`` commit of ``data_schema.storage.atomic``
applies; every other scheme is *remote* and written through ``data_schema.storage.remote``'s commit marker.

Storage options come from the environment and the provider's own configuration, never from params or stores:
for S3 the ``AWS_*`` variables (``AWS_ENDPOINT_URL`` for MinIO/Ceph/moto), ``~/.aws/config`` and profiles; for
GCS ``GOOGLE_APPLICATION_CREDENTIALS``; for any scheme fsspec's ``FSSPEC_<SCHEME>_<OPTION>`` variables and
``~/.config/fsspec``.
"""

from __future__ import annotations

import os
from typing import Any
from urllib.parse import urlsplit

from data_schema.errors import StoreError

#: The package that gives fsspec each scheme (named in the error when it is missing).
PACKAGES = {
    "s3": "s3fs",
    "s3a": "s3fs",
    "gs": "gcsfs",
    "gcs": "gcsfs",
    "az": "adlfs",
    "abfs": "adlfs",
    "abfss": "adlfs",
    "hf": "huggingface_hub",
}

#: What a user sets for each scheme's credentials and endpoint (named in access errors).
SETTINGS = {
    "s3": "AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY (or AWS_PROFILE), and AWS_ENDPOINT_URL for a non-AWS server",
    "gs": "GOOGLE_APPLICATION_CREDENTIALS (or `gcloud auth application-default login`)",
    "az": "AZURE_STORAGE_ACCOUNT_NAME and AZURE_STORAGE_ACCOUNT_KEY (or AZURE_STORAGE_CONNECTION_STRING)",
}


def scheme_of(where: str | os.PathLike[str]) -> str | None:
    """The URL scheme of ``where`` (lower case), or None for a plain path."""
    text = os.fspath(where)
    if "://" not in text:
        return None
    return urlsplit(text).scheme.lower() or None


def is_remote(where: str | os.PathLike[str]) -> bool:
    """True for a store written and read through fsspec (every URL but ``file://``)."""
    return scheme_of(where) not in (None, "file")


def normalize(where: str | os.PathLike[str]) -> str:
    """``where`` as croptrail passes it on: ``file://`` URLs become local paths, URLs lose a trailing slash."""
    text = os.fspath(where)
    scheme = scheme_of(text)
    if scheme == "file":
        parts = urlsplit(text)
        if parts.netloc not in ("", "localhost"):
            raise StoreError(
                f"{text}: a file:// URL names a local path (file:///abs/path); it has a host {parts.netloc!r}."
            )
        return parts.path or "/"
    return text.rstrip("/") if scheme else text


def portable(where: str | os.PathLike[str]) -> str:
    """``where`` as provenance records it: a URL as given; a local path inside the working directory (the project
    root, where DVC runs every stage) relative to it, so that a record made on one machine names no folder of
    that machine; any other path as given."""
    text = os.fspath(where)
    if scheme_of(text) not in (None, "file"):
        return text
    path = os.path.abspath(normalize(text))
    root = os.getcwd()
    if os.path.commonpath([path, root]) == root:
        return os.path.relpath(path, root)
    return text


def join(where: str, *parts: str) -> str:
    """``where`` / parts, for paths and URLs alike."""
    return (
        "/".join([where.rstrip("/"), *(p.strip("/") for p in parts)])
        if is_remote(where)
        else os.path.join(where, *parts)
    )


def parent_and_name(url: str) -> tuple[str, str]:
    """``s3://b/dir/raw.zarr`` -> (``s3://b/dir``, ``raw.zarr``)."""
    head, _, name = url.rstrip("/").rpartition("/")
    if not name or head.endswith(":/") or head.endswith(":"):
        raise StoreError(
            f"{url} names a bucket, not a store in it: give the store a name, e.g. {url.rstrip('/')}/raw.zarr."
        )
    return head, name


def filesystem(url: str) -> tuple[Any, str]:
    """The fsspec filesystem of a remote ``url`` and the path inside it (bucket/key...).

    A scheme whose package is missing names the package; a scheme fsspec does not know says so.
    """
    import fsspec

    scheme = scheme_of(url) or ""
    try:
        fs, path = fsspec.core.url_to_fs(url)
    except ImportError:
        package = PACKAGES.get(scheme, f"the fsspec implementation of {scheme}://")
        raise StoreError(
            f"{url}: {scheme}:// stores need the package {package}, which is not installed. "
            f"Install it (`pip install {package}`) or use a local path."
        ) from None
    except ValueError as exc:
        raise StoreError(
            f"{url}: fsspec does not know the scheme {scheme}:// ({exc}). Use s3://, gs://, "
            "memory://, file:// or a local path."
        ) from None
    return fs, str(path).rstrip("/")


def access_error(url: str, exc: BaseException, doing: str) -> StoreError:
    """A clear error for a failed request to object storage: unreachable endpoint, missing credentials, no bucket."""
    scheme = scheme_of(url) or ""
    settings = SETTINGS.get("s3" if scheme == "s3a" else "gs" if scheme == "gcs" else scheme, "the storage options")
    name = type(exc).__name__
    text = str(exc)
    if name == "NoCredentialsError" or "credentials" in text.lower() and "locate" in text.lower():
        return StoreError(f"{url}: no credentials for {scheme}:// while {doing} ({text}). Set {settings}.")
    if name in ("EndpointConnectionError", "ConnectTimeoutError", "ClientConnectorError", "ConnectionError") or (
        isinstance(exc, ConnectionError | TimeoutError)
    ):
        endpoint = os.environ.get("AWS_ENDPOINT_URL") or os.environ.get("AWS_ENDPOINT_URL_S3")
        where = f" (AWS_ENDPOINT_URL={endpoint})" if endpoint and scheme.startswith("s3") else ""
        return StoreError(
            f"{url}: cannot reach the storage endpoint{where} while {doing}: {text}. Check that the server runs "
            f"and the endpoint is right; set {settings}."
        )
    if isinstance(exc, FileNotFoundError) and "bucket" in text.lower():
        bucket = urlsplit(url).netloc
        return StoreError(f"{url}: the bucket {bucket!r} does not exist ({text}). Create it, or check the URL.")
    if isinstance(exc, PermissionError) or "AccessDenied" in text or "Forbidden" in text or "403" in text:
        return StoreError(f"{url}: access denied while {doing} ({text}). Check the credentials: set {settings}.")
    return StoreError(f"{url}: {doing} failed ({name}: {text}). Check the URL and {settings}.")


def check_access(url: str, *, write: bool) -> None:
    """Fail before any work when ``url``'s endpoint, credentials or bucket are wrong (one cheap request about the
    bucket; a missing store in an existing bucket is ``open_store``'s "no store at" error). ``write`` only changes
    the wording; memory:// has nothing to check."""
    fs, path = filesystem(url)
    bucket = path.split("/", 1)[0]
    if scheme_of(url) in ("s3", "s3a"):  # a probe of its own: few retries and short timeouts, so a wrong endpoint
        import fsspec  # fails in seconds rather than after botocore's backoff

        fs = fsspec.filesystem(
            "s3",
            skip_instance_cache=True,
            config_kwargs={"connect_timeout": 5, "read_timeout": 30, "retries": {"max_attempts": 2}},
        )
    try:
        if scheme_of(url) == "memory":
            return
        if not fs.exists(bucket) and not fs.ls(bucket):
            raise FileNotFoundError(f"The specified bucket does not exist: {bucket}")
    except StoreError:
        raise
    except Exception as exc:  # botocore/aiohttp/google errors: their types are not importable without the package
        raise access_error(url, exc, "writing a store" if write else "opening a store") from None
