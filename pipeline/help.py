"""How ``croptrail <command> --help`` renders: readable at 80 columns, every default visible.

typer 0.29's rich help formatter (``typer.rich_utils``) has three habits that make the options panel hard to
read, and no setting for any of them, so :func:`install_help_format` replaces the three methods involved, once,
for every croptrail command:

- it prints a type column for every parameter, flags included (``--json <bool>`` reads as if ``--json`` took a
  value): flags get no type column, valued options their ``metavar`` or a short word (``N``, ``X``, ``TEXT``,
  ``PATH``), arguments only their name;
- it shows no default for an option whose value comes from ``params.yaml`` (the flag's own default is ``None``):
  such an option shows ``[default: params <section>.<key> = <value>]``, the stage config's field default, where
  ``<section>`` is the command's name and ``<key>`` the option's parameter name (or the :class:`ParamsKey` its
  ``show_default`` names); any other ``show_default`` string (a path rule such as ``data/<preset>/raw.zarr``) is
  shown as written, without typer's parentheses;
- it lays help, default and "required" side by side in a ``rich.columns.Columns`` whose cells cut a word longer
  than the column with ``…`` (``data/<preset>/sequences.za…``): they become one text that wraps; a default longer
  than :data:`_SHORT_DEFAULT` characters starts its own line;
- its options table gives ``--flag`` and ``--no-flag`` a column each, so one long switch (``--no-channels-last``)
  widens the name columns of every row to ~45 of 80 characters and squeezes the help into ~29, breaking paths
  mid-word: :func:`_print_options_panel` shows a switch as ``--[no-]flag`` in a single name column.
"""

from __future__ import annotations

import re
from typing import Any

from rich import box
from rich.panel import Panel
from rich.table import Table
from rich.text import Text
from typer import rich_utils
from typer.core import TyperArgument, TyperOption


class ParamsKey(str):
    """``show_default=ParamsKey("format")``: the option sets params key ``format`` (dotted for nested sections,
    ``kiss_icp.enabled``) of the command's section, though its parameter is named otherwise."""


#: The type column of a valued option without a metavar, by typer's type label.
_SHORT_TYPES = {"<int>": "N", "<float>": "X", "<str>": "TEXT", "<path>": "PATH", "<list[str]>": "TEXT"}


class ParamsDefault:
    """A default that comes from a stage config's field: shown as ``params extract.stamps = header``."""

    def __init__(self, key: str, value: Any, rule: str | None = None, source: str | None = None) -> None:
        self.key = key
        self.value = value
        #: what an unset (None) key means, from the field's description: "(default data/<preset>/raw.zarr)"
        self.rule = rule
        #: the params file the value was read from (None: the stage config's own default)
        self.source = source

    def __str__(self) -> str:
        where = f" (from {self.source})" if self.source else ""
        if self.value is None and self.rule:
            return f"params {self.key}{where}; unset: {self.rule}"
        if self.value is None:  # an optional input or output: "null" would read as a value
            return f"params {self.key}{where}: not set"
        return f"params {self.key} = {format_value(self.value)}{where}"


def format_value(value: Any) -> str:
    """A params value as the user would write it in params.yaml (true, null, [0, 1])."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    return str(value)


def params_default(command: str | None, key: str | None, *, read_file: bool = True) -> ParamsDefault | None:
    """The config field default of key ``key`` (dotted: nested) of section ``command``, or ./params.yaml's value for
    it (``read_file``: what ``--help`` shows; docs/options.md shows the tool's own); None if there is none."""
    from pydantic import BaseModel

    from pipeline.params import SECTIONS, layout_paths, section_model

    if command is None or key is None or command not in SECTIONS:
        return None
    model: Any = section_model(command)
    layout = layout_paths(model, "<preset>")
    if key in layout:  # a path of the default layout: its rule, e.g. data/<preset>/raw.zarr
        return ParamsDefault(f"{command}.{key}", None, layout[key])
    value: Any = None
    description = ""
    for part in key.split("."):
        if not (isinstance(model, type) and issubclass(model, BaseModel)) or part not in model.model_fields:
            return None
        field = model.model_fields[part]
        value, description = field.get_default(call_default_factory=True), field.description or ""
        model = type(value)
    if isinstance(value, BaseModel):
        return None  # a whole section: not a value to show
    rule = _RULE.search(description)
    source = None
    found, from_file = _from_params_file(command, key) if read_file else (False, None)
    if found:  # ./params.yaml sets it: that is the default this command runs with here
        value, source = from_file, "./params.yaml"
    return ParamsDefault(f"{command}.{key}", value, rule.group(1).strip() if rule else None, source)


def _from_params_file(command: str, key: str) -> tuple[bool, Any]:
    """``(True, value)`` when ./params.yaml (read as the commands read it) sets ``command.key``."""
    from pipeline.params import ParamsError, read_params

    try:
        values: Any = read_params(None)[0].get(command) or {}
    except ParamsError:
        return False, None  # a broken params.yaml is reported when the command runs, not in --help
    for part in key.split("."):
        if not isinstance(values, dict) or part not in values:
            return False, None
        values = values[part]
    return True, values


#: "(default data/<preset>/raw.zarr)", "(default: all)" in a config field's description
_RULE = re.compile(r"\(default:? ([^()]*(?:\([^()]*\)[^()]*)*)\)")


def without_default_rule(description: str) -> str:
    """A field's description without its ``(default ...)`` clause, which ``--help`` shows as the default instead."""
    return re.sub(r"\s*" + _RULE.pattern, "", description).strip()


def _is_flag(param: TyperOption) -> bool:
    return bool(param.is_flag or param.count)


def _option_type(self: TyperOption, ctx: Any) -> str | None:
    if _is_flag(self):
        return None
    shown = _ORIGINAL["option_type"](self, ctx)
    return _SHORT_TYPES.get(shown, shown) if self.metavar is None else shown


def _argument_type(self: TyperArgument, ctx: Any) -> str | None:
    return None  # the name column already shows the argument's metavar


def _option_default(self: TyperOption, *, ctx: Any) -> Any:
    value = _ORIGINAL["option_default"](self, ctx=ctx)
    if value is None and not isinstance(self.show_default, str) and self.show_default is not False:
        return params_default(ctx.command.name, self.name)
    return value


def _default_string(
    self: TyperOption | TyperArgument, *, ctx: Any, show_default_is_str: bool, default_value: Any
) -> str:
    if isinstance(self.show_default, ParamsKey):
        return str(params_default(ctx.command.name, str(self.show_default)) or "")
    if show_default_is_str:
        return str(self.show_default)
    if isinstance(default_value, ParamsDefault):
        return str(default_value)
    original = _ORIGINAL["option_string" if isinstance(self, TyperOption) else "argument_string"]
    return str(original(self, ctx=ctx, show_default_is_str=show_default_is_str, default_value=default_value))


#: A default shown after the help on the same line only when it is at most this long ("[default: 4]").
_SHORT_DEFAULT = 24


def _parameter_help(*, param: Any, ctx: Any, markup_mode: Any) -> Text:
    columns = _ORIGINAL["parameter_help"](param=param, ctx=ctx, markup_mode=markup_mode)
    text = Text(overflow="fold")
    for item in columns.renderables:
        if isinstance(item, Text):  # markdown help is not used by croptrail (rich markup mode)
            if text:
                long_default = item.plain.startswith("[default:") and len(item.plain) > _SHORT_DEFAULT
                text.append("\n" if long_default else " ")
            text.append(item)
    return text


def _option_names(param: TyperOption | TyperArgument) -> str:
    """``--cache`` and ``--no-cache`` as ``--[no-]cache``; other names joined by commas, aliases after a slash."""
    if isinstance(param, TyperArgument):
        return str(param.display_name_raw) + ("..." if param.metavar is None and param.nargs != 1 else "")
    primary = sorted(param.opts, key=lambda opt: (not opt.startswith("--"), opt))
    secondary = list(param.secondary_opts)
    longs = [opt for opt in primary if opt.startswith("--")]
    if len(longs) == 1 and secondary == ["--no-" + longs[0][2:]]:
        return ",".join(["--[no-]" + longs[0][2:], *[opt for opt in primary if not opt.startswith("--")]])
    return ",".join(primary) + (" / " + ",".join(secondary) if secondary else "")


def _print_options_panel(*, name: str, params: Any, ctx: Any, markup_mode: Any, console: Any) -> None:
    """typer's options panel with one name column (see the module docstring); types and help as typer's."""
    if not params:
        return
    required = any(param.required for param in params)
    table = Table(highlight=True, show_header=False, expand=True, box=None, padding=(0, 1), pad_edge=False)
    if required:
        table.add_column(no_wrap=True)
    table.add_column(no_wrap=True)
    table.add_column(no_wrap=True)
    table.add_column(ratio=1, overflow="fold")
    for param in params:
        types = Text(style=rich_utils.STYLE_TYPES, overflow="fold")
        shown_type = param.display_type_rich(ctx=ctx)
        if shown_type is not None:
            types.append(shown_type)
        number_range = param._get_number_range_help_str()
        if number_range:
            types.append(rich_utils.RANGE_STRING.format(number_range))
        row: list[Any] = []
        if required:
            mark = rich_utils.REQUIRED_SHORT_STRING if param.required else ""
            row.append(Text(mark, style=rich_utils.STYLE_REQUIRED_SHORT))
        names = rich_utils.highlighter(_option_names(param))
        help_text = _parameter_help(param=param, ctx=ctx, markup_mode=markup_mode)
        table.add_row(*row, names, rich_utils.types_highlighter(types), help_text)
    console.print(
        Panel(
            table,
            border_style=rich_utils.STYLE_OPTIONS_PANEL_BORDER,
            title=name,
            title_align=rich_utils.ALIGN_OPTIONS_PANEL,
            box=box.ROUNDED,
        )
    )


_ORIGINAL: dict[str, Any] = {}


def install_help_format() -> None:
    """Replace the typer methods described above (idempotent)."""
    if _ORIGINAL:
        return
    _ORIGINAL.update(
        option_type=TyperOption.display_type_rich,
        option_default=TyperOption._extract_default_help_str,
        option_string=TyperOption._get_default_string,
        argument_string=TyperArgument._get_default_string,
        parameter_help=rich_utils._get_parameter_help,
        options_panel=rich_utils._print_options_panel,
    )
    TyperOption.display_type_rich = _option_type  # type: ignore[method-assign]  # typer has no setting for this
    TyperArgument.display_type_rich = _argument_type  # type: ignore[method-assign,assignment]  # same
    TyperOption._extract_default_help_str = _option_default  # type: ignore[method-assign]  # same
    TyperOption._get_default_string = _default_string  # type: ignore[method-assign]  # same
    TyperArgument._get_default_string = _default_string  # type: ignore[method-assign]  # same
    rich_utils._get_parameter_help = _parameter_help  # type: ignore[assignment]  # same
    rich_utils._print_options_panel = _print_options_panel  # same
