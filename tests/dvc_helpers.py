"""Scratch git + DVC repositories for the pipeline tests: the real `croptrail` commands run through `dvc repro`."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent


def run_in(args: list[str], cwd: Path, timeout: int = 900) -> subprocess.CompletedProcess[str]:
    """``args`` in ``cwd`` with this venv's commands first on PATH and a git identity (CI has none)."""
    env = {
        **os.environ,
        "PATH": f"{BIN}:{os.environ['PATH']}",
        "DVC_NO_ANALYTICS": "1",
        "COLUMNS": "120",
        "GIT_AUTHOR_NAME": "ci",
        "GIT_AUTHOR_EMAIL": "ci@example.org",
        "GIT_COMMITTER_NAME": "ci",
        "GIT_COMMITTER_EMAIL": "ci@example.org",
    }
    return subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
