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


def init_repo(repo: Path) -> None:
    """A scratch git + DVC repository of what ``repo`` holds, committed once (DVC wants a git history)."""
    for command in (["git", "init", "-q"], [str(BIN / "dvc"), "init", "-q"], ["git", "add", "-A"]):
        result = run_in(command, repo)
        assert result.returncode == 0, result.stderr
    result = run_in(["git", "commit", "-qm", "scratch"], repo)
    assert result.returncode == 0, result.stderr
