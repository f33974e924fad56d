"""Command-line options derived from the stage configs: a parameter is declared once, as a config field.

:func:`config_options` gives a command one typer option per field of its stage's config that was declared with
``stages.options.option`` (nested sections included: ``kiss_icp.enabled`` -> ``--kiss-icp``). From the field it
takes the flag name (``--<key>``, ``_`` as ``-``, unless the declaration names another), the metavar, the help (the
field's description: a ``(default ...)`` clause moves to the default column, a ``Literal``'s choices are named if
the description does not name them all), booleans as ``--x/--no-x`` switches, and how the typed text is parsed
(comma lists, ``WxH`` sizes, a count or ``auto``). ``--help`` shows the default from ``pipeline/help.py``: the
params file's value, else the field's.

The options every stage command shares (``--json``, ``--params``, and on request ``--seeds``, the layout's
``--preset``, ``--workers``, ``--scheduler``) are declared once here and reach the command as one :class:`Common`.
The command itself keeps only what is its own (a syntax of its own, the summary rendering) and receives the options
that were given as ``overrides``: config key (dotted for a nested field) -> parsed value, for
:func:`pipeline.params.stage_config`. The config module is imported when the application is built, which is why
``pipeline/cli.py`` builds only the command that is run. :func:`reference_markdown` writes docs/options.md from the
same declarations.
"""

from __future__ import annotations

import functools
import inspect
import types
import typing
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar, get_args, get_origin

import typer
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from pipeline.app import (
    JsonOption,
    LayoutPresetOption,
    ParamsOption,
    SchedulerOption,
    WorkersOption,
    friendly_errors,
)
from pipeline.help import ParamsKey, format_value, params_default, without_default_rule
from pipeline.params import ParamsError, matrix_seeds, section_model
from stages.options import declared_options, flag_of

F = TypeVar("F", bound=Callable[..., Any])
#: The parameter of a decorated command that receives the options given.
OVERRIDES = "overrides"
#: The parameter that receives the options every stage command shares (:class:`Common`).
COMMON = "common"


@dataclass(frozen=True)
class Common:
    """The options stage commands share, declared once here (``pipeline.app``'s aliases): ``--json`` and
    ``--params`` on every one; ``--seeds``, ``--preset`` (the layout's), ``--workers`` and ``--scheduler`` where
    asked for."""

    as_json: bool = False
    params: Path | None = None
    preset: str | None = None
    workers: int | None = None
    scheduler: str | None = None
    seeds: list[int] | None = None  # --seeds, else params <stage>.seeds, else params train.seeds (None: the config's)


def _seeds_option(section: str) -> Any:
    return Annotated[
        str | None,
        typer.Option(
            "--seeds",
            metavar="0,1,2",
            help="Seeds of every experiment, comma-separated.",
            show_default=f"params {section}.seeds, else params train.seeds",
        ),
    ]


#: Common's options: name -> (annotation for a section, default), in the order --help shows them (after the
#: stage's own).
_COMMON_OPTIONS: dict[str, tuple[Callable[[str], Any], Any]] = {
    "seeds": (_seeds_option, None),
    "preset": (lambda _: LayoutPresetOption, None),
    "as_json": (lambda _: JsonOption, False),
    "params": (lambda _: ParamsOption, None),
    "workers": (lambda _: WorkersOption, None),
    "scheduler": (lambda _: SchedulerOption, None),
}
#: Common options every command gets (the others on request: ``config_options(..., common=(...))``).
_ALWAYS = ("as_json", "params")


@dataclass(frozen=True)
class ConfigOption:
    """One command-line option derived from one config field."""

    key: str  # config key, dotted for a nested field
    name: str  # the Python parameter's name (the flag's, ``-`` as ``_``)
    flag: str
    kind: type  # what typer parses: bool, int, float or str
    form: str  # how the parsed value becomes the field's (stages.options.Form)
    item: type  # list items' type (form "list")
    typer_option: Any
    names: str  # as typed: --flag, or --x/--no-x for a switch

    def value(self, given: Any) -> Any:
        """The field's value for what was typed (None: not given)."""
        if given is None or self.form == "text":
            return given
        if self.form == "list":
            items = [v.strip() for v in str(given).split(",") if v.strip()]
            try:
                return [self.item(v) for v in items]
            except ValueError:
                raise ParamsError(
                    f"{self.flag} {given!r}: give comma-separated {self.item.__name__} values, e.g. "
                    f"{','.join(['1', '2'] if self.item is not str else ['a', 'b'])}."
                ) from None
        if self.form == "count_or_auto":
            if given == "auto":
                return given
            try:
                return int(given)
            except ValueError:
                raise ParamsError(f"{self.flag} {given!r}: give a number or 'auto'.") from None
        if self.form == "size":
            return parse_size(str(given), self.flag)
        raise TypeError(f"{self.key}: unknown option form {self.form!r}")  # a croptrail bug: stages.options.Form


def parse_size(value: str, flag: str = "--size") -> list[int] | str:
    """``"128x96"`` -> [128, 96] (width x height); any other word stays a word: a named size (``bup20``, ``sb20``),
    which the stage config checks against its names."""
    text = value.strip().lower()
    if "x" not in text or not text.replace("x", "").isdigit():
        if text.isalnum() and not text.isdigit():
            return text
        raise ParamsError(f"{flag} {value!r}: write WIDTHxHEIGHT, e.g. 128x96 (both multiples of 16), or a named size.")
    try:
        width, height = (int(v) for v in text.split("x"))
    except ValueError:
        raise ParamsError(f"{flag} {value!r}: write WIDTHxHEIGHT, e.g. 128x96 (both multiples of 16).") from None
    return [width, height]


def config_options(section: str, common: tuple[str, ...] = ()) -> Callable[[F], F]:
    """Decorator: ``command`` gets the options of ``section``'s config and receives them as ``overrides``, and the
    shared options (``--json``, ``--params``, plus those ``common`` names of ``seeds``, ``preset``, ``workers``,
    ``scheduler``)
    as ``common``, a :class:`Common`; a command that declares one of those names itself keeps its own.

    The derived options come first, in the config's field order, then the command's own parameters. The config is
    read when typer first asks for the signature (building the application), not at import: importing a command
    module stays cheap, and ``pipeline/cli.py`` builds only the command that runs. The command is called inside
    ``friendly_errors`` (a bad value typed is a user error), so it needs no decorator of its own."""

    unknown = [c for c in common if c not in _COMMON_OPTIONS]
    if unknown:
        raise TypeError(f"unknown common option(s) {unknown}; there are {', '.join(_COMMON_OPTIONS)}")  # a bug

    def decorate(command: F) -> F:
        return ConfigCommand(section, command, (*_ALWAYS, *common))  # type: ignore[return-value]  # same call

    return decorate


class ConfigCommand:
    """A command with its config's options: what typer sees is :attr:`__signature__` and :attr:`__annotations__`
    (derived on first use), what it calls is the command with the options given collected as ``overrides``."""

    def __init__(self, section: str, command: Callable[..., Any], common: tuple[str, ...] = _ALWAYS) -> None:
        self.section = section
        self.command = command
        own = inspect.signature(command).parameters
        #: the common options this command gets from Common (the ones it does not declare itself)
        self.common = [c for c in _COMMON_OPTIONS if c in common and c not in own] if COMMON in own else []
        functools.update_wrapper(self, command, assigned=("__module__", "__name__", "__qualname__", "__doc__"))
        del self.__dict__["__wrapped__"]  # typer must read this object's signature, not the command's

    @functools.cached_property
    def options(self) -> list[ConfigOption]:
        options = list(derived_options(section_model(self.section)))
        taken = {name for name in inspect.signature(self.command).parameters if name not in (OVERRIDES, COMMON)}
        taken |= set(self.common)
        clash = [o.name for o in options if o.name in taken]
        if clash:  # a croptrail bug: the command declares by hand what its config declares
            raise TypeError(f"croptrail {self.section}: {', '.join(clash)} declared by the command and by its config")
        return options

    @functools.cached_property
    def __signature__(self) -> inspect.Signature:
        skip = (OVERRIDES, COMMON)
        own = [p for name, p in inspect.signature(self.command).parameters.items() if name not in skip]
        generated = [
            inspect.Parameter(o.name, inspect.Parameter.KEYWORD_ONLY, default=None, annotation=_annotation(o))
            for o in self.options
        ]
        shared = [
            inspect.Parameter(
                n, inspect.Parameter.KEYWORD_ONLY, default=_COMMON_OPTIONS[n][1], annotation=_COMMON_OPTIONS[n][0]
            )
            for n in self.common
        ]
        return inspect.Signature([*generated, *(p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own), *shared])

    @functools.cached_property
    def __annotations__(self) -> dict[str, Any]:  # type: ignore[override]  # typer's get_type_hints reads it
        own = typing.get_type_hints(self.command, include_extras=True)
        own.pop(OVERRIDES, None)
        own.pop(COMMON, None)
        shared = {n: self._common_type(n) for n in self.common}
        return {**{o.name: _annotation(o) for o in self.options}, **own, **shared}

    def _common_type(self, name: str) -> Any:
        return _COMMON_OPTIONS[name][0](self.section)

    def __call__(self, **kwargs: Any) -> Any:
        return friendly_errors(self._run)(**kwargs)  # a bad value typed is a user error like any other

    def _run(self, **kwargs: Any) -> Any:
        overrides: dict[str, Any] = {}
        for option in self.options:
            if option.name in kwargs:
                value = option.value(kwargs.pop(option.name))
                if value is not None:
                    overrides[option.key] = value
        if self.common:
            given = {n: kwargs.pop(n) for n in self.common if n in kwargs}
            if "seeds" in self.common:  # the DVC matrix's seeds unless this stage's section names its own
                given["seeds"] = matrix_seeds(self.section, given.get("seeds"), given.get("params"))
            kwargs[COMMON] = Common(**given)
        return self.command(overrides=overrides, **kwargs)


def derived_options(model: type[BaseModel]) -> Iterator[ConfigOption]:
    """Every field of ``model`` (and of its nested sections) declared with ``stages.options.option``."""
    for key, field, hints in declared_options(model):
        yield _option(key, field, hints)


def _option(key: str, field: FieldInfo, hints: dict[str, Any]) -> ConfigOption:
    flag = flag_of(key, hints)
    name = flag.removeprefix("--").replace("-", "_")
    kind, form, item, choices = _kind(field.annotation)
    form = str(hints.get("form") or form)
    if form in ("size", "count_or_auto"):
        kind = str
    help_text = _help(field.description or "", choices)
    shown: Any = hints.get("show_default") or (ParamsKey(key) if name != key else None)
    metavar = hints.get("metavar") or _metavar(kind, form, choices)
    default_shown = shown if shown is not None else True
    if kind is bool:
        switch = str(hints.get("flag") or "")
        names = switch if "/" in switch else f"{flag}/--no-{flag.removeprefix('--')}"
        info = typer.Option(names, help=help_text, show_default=default_shown)
    else:
        names = flag
        info = typer.Option(flag, metavar=metavar, help=help_text, show_default=default_shown)
    return ConfigOption(key, name, flag, kind, form, item, info, names)


def _annotation(option: ConfigOption) -> Any:
    return Annotated[option.kind | None, option.typer_option]


def _kind(annotation: Any) -> tuple[type, str, type, tuple[Any, ...]]:
    """(typer's type, form, list item type, Literal choices) of a field's annotation, None removed."""
    args = [a for a in (get_args(annotation) if _is_union(annotation) else (annotation,)) if a is not type(None)]
    if len(args) != 1:
        return str, "text", str, ()  # e.g. int | str: parsed by its form, checked by the config
    annotation = args[0]
    origin = get_origin(annotation)
    if origin is Literal:
        choices = get_args(annotation)
        return (int if all(isinstance(c, int) for c in choices) else str), "text", str, choices
    if origin in (list, tuple):
        items = [a for a in get_args(annotation) if a is not Ellipsis]
        item = items[0] if items and items[0] in (int, float, str) else str
        return str, "list", item, ()
    if annotation in (bool, int, float):
        return annotation, "text", str, ()
    return str, "text", str, ()  # str, Path


def _is_union(annotation: Any) -> bool:
    return get_origin(annotation) in (typing.Union, types.UnionType)


def _help(description: str, choices: tuple[Any, ...]) -> str:
    text = without_default_rule(description)  # the "(default ...)" clause is shown as the default
    if choices and not all(str(c) in text for c in choices):
        text += f" ({' | '.join(str(c) for c in choices)})"
    if text and not _is_code(text.split()[0].rstrip(",:;"), choices):
        text = text[:1].upper() + text[1:]
    return text if not text or text.endswith((".", "?", "!")) else text + "."


#: First words of a help text that are names, not prose: never capitalised.
_NAMES = ("torch",)


def _is_code(word: str, choices: tuple[Any, ...]) -> bool:
    """Whether the help's first word is a name as typed (``raw.zarr``, ``unet``, ``torch.compile``, ``32-true``)."""
    return any(c in word for c in "._-0123456789") or word in _NAMES or word in {str(c) for c in choices}


def _metavar(kind: type, form: str, choices: tuple[Any, ...]) -> str | None:
    if form == "list":
        return "A,B"
    if form == "size":
        return "WxH"
    if form == "count_or_auto":
        return "N|auto"
    if kind is str:
        return "NAME"
    return None  # int, float: pipeline/help.py shows N and X


# --------------------------------------------------------------------------------------------- the docs table

#: The generated part of docs/options.md lies between these lines.
REFERENCE_MARKERS = (
    "<!-- options: generated by `python -m pipeline.options --update docs/options.md` -->",
    "<!-- /options -->",
)


def reference_markdown(sections: list[str] | None = None) -> str:
    """One table per stage command of the options its config declares: flag, params key, the config's default and
    the help, from the same declarations ``--help`` reads (params.yaml's values are not shown: they are a project's,
    not the tool's)."""
    from pipeline.params import SECTIONS

    out = []
    for section in sections or list(SECTIONS):
        model = section_model(section)
        rows = []
        for key, field, hints in declared_options(model):
            option = _option(key, field, hints)
            default = params_default(section, key, read_file=False)  # the rule --help follows, without params.yaml
            if hints.get("show_default"):
                shown = str(hints["show_default"])
            elif default is not None and default.value is None and default.rule:
                shown = default.rule
            else:
                shown = f"`{format_value(None if default is None else default.value)}`"
            what = _cell(option.typer_option.help)
            rows.append(f"| `{option.names}` | `{section}.{key}` | {_cell(shown)} | {what} |")
        header = ["| flag | params key | default | what |", "|---|---|---|---|"]
        out += [f"### croptrail {section}", "", *header, *rows, ""]
    return "\n".join(out).rstrip() + "\n"


def _cell(text: str) -> str:
    """Markdown table cell text: ``|`` escaped, ``<preset>`` kept visible (outside backticks it would be HTML)."""
    if text.startswith("`") and text.endswith("`"):
        return text
    return str(text).replace("|", "\\|").replace("<", "&lt;").replace(">", "&gt;")


def update_reference(path: str) -> None:
    file = Path(path)
    text = file.read_text()
    start, end = REFERENCE_MARKERS
    head, tail = text.index(start) + len(start), text.index(end)
    file.write_text(text[:head] + "\n" + reference_markdown() + text[tail:])


if __name__ == "__main__":  # python -m pipeline.options --update docs/options.md
    import sys

    if sys.argv[1:2] == ["--update"]:
        update_reference(sys.argv[2])
    else:
        print(reference_markdown())
