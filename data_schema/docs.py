"""The README's store tables, generated from the specs so that documentation and contract cannot drift.

``python -m data_schema.docs`` prints them; a test checks that README.md contains exactly this text.
"""

from __future__ import annotations

from data_schema.spec import SPECS, StoreSpec


def spec_markdown(spec: StoreSpec) -> str:
    lines = [
        f"#### `{spec.kind}` (schema version {spec.version}) — groups: `{'/'.join('<' + lvl + '>' for lvl in spec.levels)}`",
        "",
        spec.description,
        "",
        "| array | dims | dtype | units | required | meaning |",
        "|---|---|---|---|---|---|",
    ]
    for a in spec.arrays:
        lines.append(
            f"| `{a.path}` | {', '.join(a.dims)} | {a.dtype} | {a.units or '-'} | {'yes' if a.required else 'no'} | {a.description} |"
        )
    if spec.group_attrs:
        lines += ["", "Group attrs: " + ", ".join(f"`{a}`" for a in spec.group_attrs) + "."]
    if spec.root_attrs:
        lines += ["", "Root attrs: " + ", ".join(f"`{a}`" for a in spec.root_attrs) + "."]
    return "\n".join(lines)


def all_specs_markdown() -> str:
    return "\n\n".join(spec_markdown(spec) for spec in SPECS.values())


if __name__ == "__main__":
    print(all_specs_markdown())
