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
#: What the pipeline must know about a field beyond its value, declared on it (:func:`facts`).
_FACTS = "croptrail_facts"
#: A zarr store a stage reads or writes: such a key may hold a URL (``data_schema.storage.location``).
StoreRole = Literal["read", "write"]


def facts(*, store: StoreRole | None = None, layout: str | None = None, resume: bool = False) -> dict[str, Any]:
    """``json_schema_extra`` that declares a field's facts, for a plain pydantic ``Field`` (:func:`option` takes the
    same keywords).

    ``store``: the key names a zarr store the stage reads or writes (a URL is allowed there and only there).
    ``layout``: where the default layout keeps it for a preset (:func:`stages.runtime.layout_path`'s rule: a store
    name such as ``raw``, ``bags``, or a report folder such as ``reports/refine``). ``resume``: the key defines the
    network or its data, so a resumed training must not change it.
    """
    declared = {"store": store, "layout": layout, "resume": resume}
    return {_FACTS: {k: v for k, v in declared.items() if v}}


def field_facts(field: FieldInfo) -> dict[str, Any]:
    extra = field.json_schema_extra
    found = extra.get(_FACTS) if isinstance(extra, dict) else None
    return dict(found) if isinstance(found, dict) else {}


def store_keys(model: type[BaseModel]) -> tuple[str, ...]:
    """The keys of ``model`` that name zarr stores (may be URLs); ``out`` among them is written."""
    return tuple(k for k, f in model.model_fields.items() if field_facts(f).get("store"))


def layout_rules(model: type[BaseModel]) -> dict[str, str]:
    """Key -> default-layout rule of every field of ``model`` that the default layout places per preset."""
    return {k: str(r) for k, f in model.model_fields.items() if (r := field_facts(f).get("layout"))}


def resume_keys(model: type[BaseModel]) -> tuple[str, ...]:
    """The keys a resumed training must keep (they define the network or its data)."""
    return tuple(k for k, f in model.model_fields.items() if field_facts(f).get("resume"))


def option(
    default: Any,
    description: str,
    *,
    flag: str | None = None,
    metavar: str | None = None,
    form: Form | None = None,
    show_default: str | None = None,
    store: StoreRole | None = None,
    layout: str | None = None,
    resume: bool = False,
    **constraints: Any,
) -> Any:
    """A config field that is also a command-line option of its stage.

    ``description`` is the field's documentation and the option's help (a ``(default ...)`` clause in it is what an
    unset value means, shown as the option's default). ``flag`` names the option where ``--<key>`` would not
    (``--loader-workers`` for ``num_workers``; ``--kiss-icp`` for ``kiss_icp.enabled``; a switch's two names,
    ``--in-sample/--held-out``), ``metavar`` the value's placeholder (``PATH``, ``WxH``), ``form`` how the typed text
    is parsed, ``show_default`` a default rule that is no params value (``checkpoints/<preset>/<experiment>/
    seed<seed>``). ``store``, ``layout`` and ``resume`` are the field's :func:`facts`. ``constraints`` are
    pydantic's (``ge``, ``le``, ...)."""
    hints = {"flag": flag, "metavar": metavar, "form": form, "show_default": show_default}
    extra = {_KEY: {k: v for k, v in hints.items() if v}, **facts(store=store, layout=layout, resume=resume)}
    return Field(default, description=description, json_schema_extra=extra, **constraints)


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
    from stages.runtime import layout_path

    return (
        option(None, "input raw.zarr", metavar="PATH", show_default=layout_path("raw", "<preset>"), store="read"),
        option(
            None,
            "input sequences.zarr",
            metavar="PATH",
            show_default=layout_path("sequences", "<preset>"),
            store="read",
        ),
        option(
            None,
            "input registration.zarr, for ST models",
            metavar="PATH",
            show_default=f"{layout_path('registration', '<preset>')} when neither --raw nor --sequences is given",
            store="read",
        ),
    )
