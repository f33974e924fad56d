"""The layering and data-contract rules of docs/architecture.md, checked on the source so that they stay true.

- Imports point one way: pipeline -> stages -> models -> data_schema. data_schema imports nothing of
  croptrail; models imports only data_schema; stages never import pipeline.
- A stage uses another stage only through that stage's package (``from stages.train import X``), never
  through one of its modules: the modules are private, the package ``__init__`` is the public face.
- Store attributes are read and written only inside data_schema (its typed readers and writers): a
  stage that spells an attribute name knows the contract a second time.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "stages", "models", "data_schema")
#: Which croptrail packages each package may import (itself included).
ALLOWED = {
    "data_schema": {"data_schema"},
    "models": {"models", "data_schema"},
    "stages": {"stages", "models", "data_schema"},
    "pipeline": {"pipeline", "stages", "models", "data_schema"},
}
#: Modules of ``stages`` that are shared by every stage rather than belonging to one.
SHARED_STAGE_MODULES = {"runtime", "options"}


def _sources(*packages: str) -> Iterator[Path]:
    for package in packages:
        yield from sorted((ROOT / package).rglob("*.py"))


def _imports(path: Path) -> Iterator[tuple[int, str]]:
    """(line, module) of every absolute import in ``path``, lazy imports inside functions included."""
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def test_every_package_is_scanned() -> None:
    """The checks below must see real files (a moved tree would make them pass vacuously)."""
    for package in PACKAGES:
        assert len(list(_sources(package))) >= 5, package


def test_imports_point_one_way() -> None:
    violations = []
    for path in _sources(*PACKAGES):
        package = path.relative_to(ROOT).parts[0]
        for line, module in _imports(path):
            top = module.split(".")[0]
            if top in PACKAGES and top not in ALLOWED[package]:
                allowed = sorted(ALLOWED[package])
                violations.append(f"{_rel(path)}:{line} imports {module} ({package} may import {allowed})")
    assert not violations, "\n".join(violations)


def test_no_stage_imports_another_stages_module() -> None:
    violations = []
    for path in _sources("stages"):
        parts = path.relative_to(ROOT).parts
        own = parts[1] if len(parts) > 2 else None  # stages/<stage>/...; None for stages/runtime.py
        for line, module in _imports(path):
            names = module.split(".")
            if names[0] != "stages" or len(names) < 3 or names[1] in SHARED_STAGE_MODULES:
                continue
            if names[1] != own:
                violations.append(f"{_rel(path)}:{line} imports {module}: use `from stages.{names[1]} import ...`")
    assert not violations, "\n".join(violations)


def test_stages_stand_side_by_side() -> None:
    """No stage uses another at all: composing stages is the CLI's (pipeline/) and DVC's job, so each can
    be read, tested and replaced on its own. Shared code lives below them (stages.runtime, models, data_schema)."""
    violations = []
    for path in _sources("stages"):
        parts = path.relative_to(ROOT).parts
        own = parts[1] if len(parts) > 2 else None
        for line, module in _imports(path):
            names = module.split(".")
            if names[0] == "stages" and len(names) > 1 and names[1] not in (own, *SHARED_STAGE_MODULES):
                violations.append(f"{_rel(path)}:{line} imports {module}: compose stages in pipeline/ or dvc.yaml")
    assert not violations, "\n".join(violations)


def test_no_stage_spells_an_array_name_to_write_it() -> None:
    """Writers mirror the readers: stages hand typed values to the per-kind writers of data_schema
    (RawRecordingWriter, PosesWriter, SequencesWriter, RegistrationWriter, PredictionsWriter), which alone know the
    array names; a ``write_array`` / ``create_array`` call in a stage is a name spelled outside the contract."""
    generic = re.compile(r"\.(write_array|create_array)\(")
    violations = [
        f"{_rel(path)}:{number}: {line.strip()}"
        for path in _sources("stages")
        for number, line in enumerate(path.read_text().splitlines(), start=1)
        if generic.search(line)
    ]
    assert not violations, "\n".join(violations)


#: Reading or writing a zarr node's ``attrs`` by key (subscript, mapping methods, copies, membership tests)
#: and hand-built attrs dicts. Typed models are fine: ``recording.attrs.class_names`` is a field of RawAttrs.
ATTRS_BY_KEY = re.compile(
    r"\.attrs\s*\["
    r"|\.attrs\.(?:get|update|setdefault|pop|keys|items|values|asdict)\b"
    r"|\bin\s+[\w.()\[\]\"']*\.attrs\b"
    r"|\b(?:dict|list|sorted|iter)\([\w.()\[\]\"']*\.attrs\)"
    r"|\b(?:root_)?attrs\s*=\s*\{"
)


@pytest.mark.parametrize("package", ["stages", "models", "pipeline"])
def test_no_store_attrs_by_string_key_outside_data_schema(package: str) -> None:
    violations = [
        f"{_rel(path)}:{number}: {line.strip()}"
        for path in _sources(package)
        for number, line in enumerate(path.read_text().splitlines(), start=1)
        if ATTRS_BY_KEY.search(line)
    ]
    assert not violations, "store attrs must go through data_schema's typed readers/writers:\n" + "\n".join(violations)


@pytest.mark.parametrize(
    ("line", "caught"),
    [
        ('K = group.attrs["K"]', True),
        ('names = raw.group(n).attrs.get("class_names")', True),
        ("shift.attrs.update({'scale_factor': 1})", True),
        ('writer.group(name, attrs={"spacing": s})', True),
        ('create_store(p, "raw", root_attrs={"recordings": r})', True),
        ('if "T_base_camera" in poses.group(name).attrs:', True),
        ("copy = {**dict(group.attrs)}", True),
        ("for key in sorted(group.attrs):", True),
        ("camera = recording.camera", False),
        ("names = recording.attrs.class_names", False),
        ("writer.group(name, attrs=spacing_attrs)", False),
    ],
)
def test_the_attrs_rule_catches_what_it_should(line: str, caught: bool) -> None:
    assert bool(ATTRS_BY_KEY.search(line)) is caught


def test_the_architecture_picture_is_the_current_one() -> None:
    from pipeline.architecture import END, START, mermaid

    page = (ROOT / "docs" / "architecture.md").read_text()
    shown = page[page.index(START) + len(START) : page.index(END)].strip()
    assert shown == mermaid().strip(), "docs/architecture.md is stale: python -m pipeline.architecture --update it"


def test_the_picture_sees_every_kind_of_import(tmp_path: Path) -> None:
    from pipeline.architecture import edges

    for package, body in {
        "stages/a/__init__.py": "from stages.b import x\nimport models.trained.load\n",
        "stages/b/__init__.py": "def f():\n    from stages import a\n",
        "models/__init__.py": "import numpy\nfrom data_schema.store import read\n",
        "data_schema/__init__.py": "",
        "pipeline/__init__.py": "",
    }.items():
        (tmp_path / package).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / package).write_text(body)
    assert edges(tmp_path) == {
        ("stages.a", "stages.b"),
        ("stages.a", "models.trained"),
        ("stages.b", "stages.a"),
        ("models", "data_schema"),
    }


def _runtime_imports(path: Path) -> Iterator[str]:
    """Modules ``path`` imports when it runs (``if TYPE_CHECKING:`` blocks left out)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", getattr(node.test, "attr", "")) == "TYPE_CHECKING":
            skip.update(id(child) for stmt in node.body for child in ast.walk(stmt))
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module


def test_storage_sits_below_the_contract() -> None:
    """data_schema/storage/ uses only data_schema's errors and spec constants (and itself) at run time, so the
    contract's modules (store.py above all) import it without a circle."""
    allowed = {"data_schema.errors", "data_schema.spec"}
    bad = [
        f"{_rel(path)} imports {module}"
        for path in sorted((ROOT / "data_schema" / "storage").glob("*.py"))
        for module in _runtime_imports(path)
        if module.startswith("data_schema") and module not in allowed and not module.startswith("data_schema.storage")
    ]
    assert not bad, "\n".join(bad)
