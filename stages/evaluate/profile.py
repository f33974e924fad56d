"""Is this run the registered benchmark profile? The params file it used against the committed profile, key by key.

A profile (``params-bench.yaml``) fixes budget, seeds and experiments before any result is seen; a run whose params
differ from it (a changed step budget, a seed dropped after looking) must not be reported as that profile. The
comparison is of the parsed YAML (comments and layout do not count), and the profile's sha256 is recorded.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import yaml

from stages.evaluate.claims import Provenance
from stages.evaluate.errors import EvaluateError


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for key, inner in value.items():
            out.update(_flatten(inner, f"{prefix}{key}."))
        return out
    return {prefix.rstrip("."): value}


def _load(path: Path, what: str) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise EvaluateError(
            f"cannot read {what} {path}: {exc.strerror}. Name an existing file (params evaluate.profile / "
            "evaluate.params_file), or leave evaluate.profile unset for a run that is not a registered profile."
        ) from None
    except yaml.YAMLError as exc:
        raise EvaluateError(f"{what} {path} is not valid YAML: {exc}. Fix the file.") from None
    if not isinstance(data, dict):
        raise EvaluateError(f"{what} {path} holds no mapping of params sections. Fix the file.")
    return data


def compare_profile(profile: str | None, params_file: str) -> Provenance:
    """The run's provenance line: no profile, the registered profile, or not it (which keys differ)."""
    if profile is None:
        return Provenance()
    registered_path, used_path = Path(profile), Path(params_file)
    registered = _flatten(_load(registered_path, "the registered profile"))
    used = _flatten(_load(used_path, "the run's params file"))
    sha = hashlib.sha256(registered_path.read_bytes()).hexdigest()[:16]
    differences = [
        f"{key} (run {used.get(key, '<unset>')!r}, profile {registered.get(key, '<unset>')!r})"
        for key in sorted(set(registered) | set(used))
        if registered.get(key, "<unset>") != used.get(key, "<unset>")
    ]
    return Provenance(profile=profile, registered=not differences, differences=differences, sha256=sha)
