"""One declaration per parameter: a stage config field that is also a command-line option.

A stage's pydantic config is where a parameter is declared: its type, default, bounds and description. A field
declared with :func:`option` instead of pydantic's ``Field`` is also a flag of the stage's command, and
``pipeline/options.py`` derives everything the CLI needs from that one declaration: the typer option (flag name,
metavar, help text from the description, choices from a ``Literal``), the default that ``--help`` shows (the
field's, or the params file's), the parsing of the value typed (comma lists, ``WxH`` sizes) and the name of the
flag in an error. Adding a parameter to a stage and its command is one edit: one ``option(...)`` field.

Nothing here imports the CLI: the hints are plain strings in the field's ``json_schema_extra`` (so the config's
JSON schema still builds), read back by :func:`cli_hints`.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, Literal

from pydantic import BaseModel, Field
from pydantic.fields import FieldInfo

#: How the text after a flag becomes the field's value (see ``pipeline/options.py``): ``text`` as typed (numbers by
#: their type), ``list``: comma-separated items of the field's item type, ``size``: ``WxH`` or a named size,
#: ``count_or_auto``: a number or ``auto``.
Form = Literal["text", "list", "size", "count_or_auto"]

_KEY = "croptrail_cli"


def option(
    default: Any,
    description: str,
    *,
    flag: str | None = None,
    metavar: str | None = None,
    form: Form | None = None,
    show_default: str | None = None,
    **constraints: Any,
) -> Any:
    """A config field that is also a command-line option of its stage.

    ``description`` is the field's documentation and the option's help (a ``(default ...)`` clause in it is what an
    unset value means, shown as the option's default). ``flag`` names the option where ``--<key>`` would not
    (``--loader-workers`` for ``num_workers``; ``--kiss-icp`` for ``kiss_icp.enabled``; a switch's two names,
    ``--in-sample/--held-out``), ``metavar`` the value's placeholder (``PATH``, ``WxH``), ``form`` how the typed text
    is parsed, ``show_default`` a default rule that is no params value (``checkpoints/<preset>/<experiment>/
    seed<seed>``). ``constraints`` are pydantic's (``ge``, ``le``, ...)."""
    hints = {"flag": flag, "metavar": metavar, "form": form, "show_default": show_default}
    return Field(
        default, description=description, json_schema_extra={_KEY: {k: v for k, v in hints.items() if v}}, **constraints
    )


def cli_hints(field: FieldInfo) -> dict[str, Any] | None:
    """The CLI hints of a field declared with :func:`option`; None for a field that is no command-line option."""
    extra = field.json_schema_extra
    if not isinstance(extra, dict) or _KEY not in extra:
        return None
    hints = extra[_KEY]
    return dict(hints) if isinstance(hints, dict) else {}


def flag_of(key: str, hints: dict[str, Any]) -> str:
    """The flag of config key ``key`` (dotted for a nested field): the declared one, else ``--<key>`` with ``_`` and
    ``.`` as ``-``."""
    return str(hints.get("flag") or "--" + key.replace("_", "-").replace(".", "-")).split("/")[0]


def declared_options(model: type[BaseModel], prefix: str = "") -> Iterator[tuple[str, FieldInfo, dict[str, Any]]]:
    """(key, field, hints) of every field of ``model`` and its nested sections declared with :func:`option`, in
    field order; a nested key is dotted (``kiss_icp.enabled``)."""
    for key, field in model.model_fields.items():
        annotation = field.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            yield from declared_options(annotation, f"{prefix}{key}.")
            continue
        hints = cli_hints(field)
        if hints is not None:
            yield f"{prefix}{key}", field, hints


def declared_flags(model: type[BaseModel]) -> dict[str, str]:
    """Config key -> flag, for every option ``model`` declares (errors name the flag the user typed)."""
    return {key: flag_of(key, hints) for key, _, hints in declared_options(model)}


def model_input_options() -> tuple[Any, Any, Any]:
    """The raw, sequences and registration options of the stages that read a model's stores (train, evaluate), by
    the one rule of ``stages.runtime.input_stores``: ``raw_field, sequences_field, registration_field``."""
    return (
        option(None, "input raw.zarr", metavar="PATH", show_default="data/<preset>/raw.zarr"),
        option(None, "input sequences.zarr", metavar="PATH", show_default="data/<preset>/sequences.zarr"),
        option(
            None,
            "input registration.zarr, for ST models",
            metavar="PATH",
            show_default="data/<preset>/registration.zarr when neither --raw nor --sequences is given",
        ),
    )
