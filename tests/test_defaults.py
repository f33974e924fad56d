"""One set of defaults: the values params.yaml documents are the code's own.

A user outside the repository (no params.yaml) gets the same pipeline as `dvc repro` inside it; a key whose
params.yaml value drifts from its config default fails here with both values named.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
import yaml

from pipeline.params import SECTIONS, section_model
from stages.sequences.config import DEFAULT_COUNTS, SplitConfig
from stages.train.config import DEFAULT_EPOCHS, DEFAULT_STEPS, TrainConfig

PARAMS = Path(__file__).resolve().parents[1] / "params.yaml"


def _same(documented: Any, default: Any) -> bool:
    """Equal as params.yaml writes them (tuples are YAML lists)."""
    return bool(json.loads(json.dumps(documented)) == json.loads(json.dumps(default)))


def _drift(documented: dict[str, Any], defaults: dict[str, Any], prefix: str) -> list[str]:
    found = []
    for key, value in documented.items():
        if key not in defaults:
            found.append(f"{prefix}{key}: in params.yaml but no such config key")
        elif isinstance(value, dict) and isinstance(defaults[key], dict):
            found += _drift(value, defaults[key], f"{prefix}{key}.")
        elif not _same(value, defaults[key]):
            found.append(f"{prefix}{key}: params.yaml {value!r}, code default {defaults[key]!r}")
    return found


@pytest.mark.parametrize("section", list(SECTIONS))
def test_params_yaml_documents_the_code_defaults(section: str) -> None:
    documented = yaml.safe_load(PARAMS.read_text()).get(section) or {}
    defaults = section_model(section)().model_dump()
    assert _drift(documented, defaults, f"{section}.") == []


def test_commented_refine_keys_are_the_code_defaults() -> None:
    """The refine section lists its advanced keys as comments (`# key: value`): they must not mislead either."""
    text = PARAMS.read_text().split("\nrefine:")[1].split("\nsequences:")[0]
    defaults = section_model("refine")().model_dump()
    checked = 0
    for line in text.splitlines():
        match = re.match(r"^  # (\w+): (.*?)(\s+# .*)?$", line)
        if not match or match.group(1) not in defaults or not match.group(2).strip():
            continue
        value = yaml.safe_load(match.group(2))
        default = defaults[match.group(1)]
        if isinstance(value, dict):
            assert _drift(value, default, f"refine.{match.group(1)}.") == []
        else:
            assert _same(value, default), (match.group(1), value, default)
        checked += 1
    assert checked >= 8  # the parse found the commented keys


def test_epochs_alone_is_an_epoch_run() -> None:
    """The default budget is steps; asking for epochs (file or flag) without steps drops the step-run defaults."""
    default = TrainConfig()
    assert (default.steps, default.epochs) == (DEFAULT_STEPS, None)
    epoch_run = TrainConfig.model_validate({"epochs": 3})
    assert (epoch_run.steps, epoch_run.epochs) == (None, 3)
    assert epoch_run.val_every_steps is None and epoch_run.decay_steps is None
    capped = TrainConfig.model_validate({"epochs": 30, "steps": 50})
    assert (capped.steps, capped.epochs, capped.val_every_steps, capped.decay_steps) == (50, 30, None, None)
    budget = TrainConfig.model_validate({"steps": 50, "val_every_steps": 25})
    assert (budget.val_every_steps, budget.decay_steps) == (25, None)
    assert TrainConfig.model_validate({"steps": None, "epochs": None}).epochs == DEFAULT_EPOCHS


def test_default_counts_give_way_to_fractions_and_lists() -> None:
    assert SplitConfig().counts == DEFAULT_COUNTS
    shares = SplitConfig.model_validate({"fractions": {"train": 0.5, "eval": 0.5}})
    assert shares.counts is None and shares.names == ["train", "eval"]
    listed = SplitConfig.model_validate({"by": "list", "lists": {"train": ["a"], "eval": ["b"]}})
    assert listed.counts is None and listed.names == ["train", "eval"]
    with pytest.raises(ValueError, match="both given"):
        SplitConfig.model_validate({"fractions": {"train": 1.0}, "counts": {"train": "rest"}})
