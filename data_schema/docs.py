"""The README's store tables, generated from the specs so that documentation and contract cannot drift.

``python -m data_schema.docs`` prints them, ``python -m data_schema.docs --update README.md`` rewrites the
README's section; a test checks that README.md contains exactly this text.
"""

from __future__ import annotations

import sys
from pathlib import Path

from data_schema.spec import SPECS, StoreSpec


def spec_markdown(spec: StoreSpec) -> str:
    levels = "/".join("<" + lvl + ">" for lvl in spec.levels)
    lines = [
        f"### `{spec.kind}` (schema version {spec.version}) — groups: `{levels}`",
        "",
        spec.description,
        "",
        "| array | dims | dtype | units | required | meaning |",
        "|---|---|---|---|---|---|",
    ]
    for a in spec.arrays:
        required = "yes" if a.required else "no"
        lines.append(
            f"| `{a.path}` | {', '.join(a.dims)} | {a.dtype} | {a.units or '-'} | {required} | {a.description} |"
        )
    if spec.group_attrs:
        lines += ["", "Group attrs: " + ", ".join(f"`{a}`" for a in spec.group_attrs) + "."]
    if spec.root_attrs:
        lines += ["", "Root attrs: " + ", ".join(f"`{a}`" for a in spec.root_attrs) + "."]
    return "\n".join(lines)


def all_specs_markdown() -> str:
    return "\n\n".join(spec_markdown(spec) for spec in SPECS.values())


START, END = "<!-- contract:", "<!-- /contract -->"


def update_readme(path: Path) -> None:
    """Replace the text between the contract markers of a README with the current tables."""
    text = path.read_text()
    head_end = text.index("\n", text.index(START)) + 1
    tail = text.index(END)
    path.write_text(text[:head_end] + all_specs_markdown() + "\n" + text[tail:])


if __name__ == "__main__":
    if sys.argv[1:2] == ["--update"]:
        update_readme(Path(sys.argv[2]))
    else:
        print(all_specs_markdown())
