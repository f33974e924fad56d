"""params.yaml -> typed stage configs, with command-line flags on top.

One section per stage, each mapping one to one onto the stage's pydantic ``Config`` (unknown keys and
wrong types are errors that name the key and the file). DVC reads the same file for its ``params``.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from data_schema.errors import CroptrailError, pydantic_message
from stages.options import declared_flags, layout_rules, store_keys
from stages.runtime import layout_path, preset_store

DEFAULT_PARAMS = Path("params.yaml")

#: Section name -> "module:Config" of the stage it configures (imported only when used).
SECTIONS: dict[str, str] = {
    "simulate": "stages.simulate.config:SimulateConfig",
    "extract": "stages.extract.config:ExtractConfig",
    "sequences": "stages.sequences.config:SequencesConfig",
    "register": "stages.register.config:RegisterConfig",
    "refine": "stages.refine.config:RefineConfig",
    "train": "stages.train.config:TrainConfig",
    "evaluate": "stages.evaluate.config:EvaluateConfig",
    "predict": "stages.predict.config:PredictConfig",
    "robustness": "stages.robustness.config:RobustnessConfig",
    "nuisances": "stages.nuisances.config:NuisancesConfig",
}

C = TypeVar("C", bound=BaseModel)


class ParamsError(CroptrailError):
    pass


def read_params(path: Path | None) -> tuple[dict[str, Any], Path]:
    """The parsed params file; the default ``params.yaml`` may be absent (then every default applies)."""
    explicit = path is not None
    path = path or DEFAULT_PARAMS
    if not path.exists():
        if explicit:
            raise ParamsError(f"params file {path} does not exist; pass an existing file to --params.")
        return {}, path
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ParamsError(f"{path} is not valid YAML: {exc}") from None
    if not isinstance(data, Mapping):
        raise ParamsError(
            f"{path} must be a mapping of stage sections (simulate:, extract:, ...), not {type(data).__name__}."
        )
    unknown = [str(k) for k in data if k not in SECTIONS]
    if unknown:
        guesses = "".join(_did_you_mean(name, SECTIONS, "section") for name in unknown)
        raise ParamsError(
            f"{path}: unknown section(s) {', '.join(unknown)}{guesses}; known sections are "
            f"{', '.join(SECTIONS) or 'none'}."
        )
    check_trained_by_the_matrix(data, path)
    return dict(data), path


def _default(section: str, key: str) -> Any:
    return section_model(section).model_fields[key].get_default(call_default_factory=True)


def _section(data: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    value = data.get(name)
    return value if isinstance(value, Mapping) else {}


def _value(data: Mapping[str, Any], section: str, key: str) -> Any:
    """``section.key`` of the params file, else the config's default (its stage config imported only then)."""
    values = _section(data, section)
    return values[key] if key in values else _default(section, key)


def _listed(data: Mapping[str, Any], section: str, key: str) -> list[Any]:
    value = _value(data, section, key)
    return list(value) if isinstance(value, list | tuple) else []  # a wrong type is the section's own error


def check_trained_by_the_matrix(data: Mapping[str, Any], path: Path) -> None:
    """Refuse a params file whose robustness or predict section names a model the experiment matrix does not train,
    before any stage runs: the matrix is ``evaluate.experiments`` x ``train.seeds`` and ``evaluate.ablations`` x
    ``evaluate.ablation_seeds`` (what dvc.yaml's train stages iterate over). Only the sections the file has are
    checked (a stage's own file for one command need not describe the pipeline)."""
    if not any(isinstance(data.get(section), Mapping) for section in ("robustness", "predict")):
        return
    seeds = _listed(data, "train", "seeds")
    trained = {(e, s) for e in _listed(data, "evaluate", "experiments") for s in seeds}
    trained |= {
        (e, s) for e in _listed(data, "evaluate", "ablations") for s in _listed(data, "evaluate", "ablation_seeds")
    }
    problems = []
    if isinstance(data.get("robustness"), Mapping):
        for key in ("experiments", "baselines"):
            for experiment in _listed(data, "robustness", key):
                missing = [s for s in seeds if (experiment, s) not in trained]
                if missing:
                    problems.append(f"robustness.{key} names {experiment!r} (seeds {missing}: train.seeds)")
    if isinstance(data.get("predict"), Mapping):
        experiment, seed = _value(data, "predict", "experiment"), _value(data, "predict", "seed")
        if (experiment, seed) not in trained:
            problems.append(f"predict.experiment {experiment!r} with predict.seed {seed}")
    if problems:
        raise ParamsError(
            f"{path}: {'; '.join(problems)}, which the experiment matrix does not train (evaluate.experiments x "
            "train.seeds, evaluate.ablations x evaluate.ablation_seeds): add them to evaluate.experiments (or "
            "evaluate.ablations with those seeds) or remove them, so that dvc repro does not train the matrix only "
            "to fail at its last stages."
        )


#: The preset a command's default layout uses when neither ``--preset`` nor the params file names one.
DEFAULT_PRESET = "field"


def layout_paths(model: type[BaseModel], preset: str) -> dict[str, str]:
    """The default paths of a stage config for ``preset``, from its fields' ``layout`` declarations
    (``stages.options.facts``), e.g. refine: raw ``data/field/raw.zarr``. dvc.yaml passes every path explicitly, so
    these defaults never change the pipeline."""
    return {key: layout_path(rule, preset) for key, rule in layout_rules(model).items()}


def param_value(section: str, key: str, params_path: Path | None, flag: Any = None) -> Any:
    """``flag`` if given, else the params file's ``section.key`` (None when neither sets it)."""
    if flag is not None:
        return flag
    values = read_params(params_path)[0].get(section) or {}
    return values.get(key) if isinstance(values, Mapping) else None


def stage_config(
    section: str,
    model: type[C],
    params_path: Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    *,
    preset: str | None = None,
    flags: Mapping[str, str] | None = None,
) -> C:
    """The config of one stage: defaults <- the preset's layout (:func:`layout_paths`, with ``preset``) <- params file
    section <- flags that were given (not None).

    ``overrides`` are keyed by config key; an error in one of them names the flag the user typed: ``--<key>``
    with ``_`` as ``-``, or ``flags[key]`` where the flag is named otherwise (``{"num_workers": "--loader-workers"}``).
    """
    params, path = read_params(params_path)
    values = params.get(section) or {}
    if not isinstance(values, Mapping):
        raise ParamsError(f"{path}: section '{section}' must be a mapping of keys, not {type(values).__name__}.")
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    layout = layout_paths(model, preset) if preset is not None else {}
    merged = _with_nested({**layout, **values}, given)
    named = {**declared_flags(model), **(flags or {})}
    cli = {key: named.get(key, "--" + key.replace("_", "-").replace(".", "-")) for key in given}
    cli.update({key.split(".")[0]: flag for key, flag in list(cli.items()) if "." in key})
    top_given = {key.split(".")[0]: value for key, value in given.items()}
    try:
        config = model.model_validate(merged)
    except ValidationError as exc:
        from_file = set(values) - set(top_given)
        raise ParamsError(_explain(exc, model, section, path, from_file, cli, {**given, **top_given})) from None
    check_store_urls(section, config, {k: v for k, v in cli.items() if "." not in k})
    return config


def _with_nested(values: Mapping[str, Any], given: Mapping[str, Any]) -> dict[str, Any]:
    """``values`` with ``given`` on top; a dotted key (``kiss_icp.enabled``, a nested section's field) replaces that
    one field and keeps the section's others (the params file's, else the config's defaults)."""
    merged = dict(values)
    for key, value in given.items():
        *parents, leaf = key.split(".")
        node = merged
        for part in parents:
            inner = node.get(part)
            node[part] = dict(inner) if isinstance(inner, Mapping) else {}
            node = node[part]
        node[leaf] = value
    return merged


def check_store_urls(section: str, config: BaseModel, flags: Mapping[str, str] | None = None) -> None:
    """Refuse a URL where a stage needs a local path, and check every store URL's endpoint, credentials and bucket
    before any work (``data_schema.storage.location.check_access``): the error names the URL and what to set."""
    from data_schema.errors import StoreError
    from data_schema.storage.location import check_access, is_remote

    allowed = store_keys(type(config))  # declared on the fields: stages.options.facts(store=...)
    urls: list[tuple[str, str, str]] = []  # (key, flag, url)
    for key, value in config.model_dump().items():
        for item in value if isinstance(value, list) else [value]:
            if isinstance(item, str) and is_remote(item):
                urls.append((key, (flags or {}).get(key, f"{section}.{key}"), item))
    for key, flag, item in urls:  # every refusal before the first request
        if key not in allowed:
            what = (
                "bag inputs are read from local files (rosbags and mcap open files, not URLs): copy them to "
                "local disk first (e.g. `aws s3 cp --recursive URL bags/`)"
                if section == "extract" and key == "inputs"
                else "only zarr stores can be URLs here; "
                + (f"{section}'s stores are {', '.join(allowed)}" if allowed else f"{section} writes local files")
            )
            raise ParamsError(f"{flag} = {item}: {what}. Give a local path.")
    for key, flag, item in urls:
        try:
            check_access(item, write=key == "out")
        except StoreError as exc:
            raise ParamsError(f"{flag}: {exc}") from None


def section_model(section: str) -> type[BaseModel]:
    module, _, name = SECTIONS[section].partition(":")
    model = getattr(importlib.import_module(module), name)
    if not (isinstance(model, type) and issubclass(model, BaseModel)):
        raise TypeError(f"SECTIONS[{section!r}] = {SECTIONS[section]!r} names no pydantic model")  # a croptrail bug
    return model


def _did_you_mean(name: str, known: Any, what: str = "", prefix: str = "") -> str:
    close = difflib.get_close_matches(name, [str(k) for k in known], n=1, cutoff=0.6)
    return f" (did you mean {what + ' ' if what else ''}'{prefix}{close[0]}'?)" if close else ""


def _fields_at(model: type[BaseModel], loc: tuple[Any, ...]) -> list[str]:
    """The keys the (nested) section ``loc`` of ``model`` accepts, for a "did you mean"."""
    current: Any = model
    for part in loc:
        field = current.model_fields.get(str(part))
        if field is None:
            return []
        nested = [a for a in (field.annotation, *getattr(field.annotation, "__args__", ())) if _is_model(a)]
        if not nested:
            return []
        current = nested[0]
    return list(current.model_fields)


def _is_model(value: Any) -> bool:
    return isinstance(value, type) and issubclass(value, BaseModel)


def _explain(
    exc: ValidationError,
    model: type[BaseModel],
    section: str,
    path: Path,
    from_file: set[str],
    cli: Mapping[str, str],
    given: Mapping[str, Any],
) -> str:
    """One clause per problem: a flag's names the flag as typed, a params key's the key and the file."""
    problems = []
    in_file = False  # a problem in the params file: the advice may be to remove the key
    for error in exc.errors():
        message = pydantic_message(error)
        loc = tuple(error["loc"])
        key = ".".join(str(p) for p in loc)
        if not loc:  # a model-level validator: it concerns the section as a whole, no single key
            flags_typed = [f"{cli[k]} {_as_typed(given[k])}" for k in cli]
            origin = ", ".join(([str(path)] if from_file else []) + flags_typed) or "the defaults"
            problems.append(f"{section} parameters (from {origin}): {message}")
            in_file = in_file or bool(from_file)
            continue
        top = str(loc[0])
        if error["type"] == "extra_forbidden" and top in cli:  # no flag sets an unknown key: a caller's override
            guess = _did_you_mean(str(loc[-1]), _fields_at(model, loc[:-1]), prefix=f"{section}.")
            problems.append(f"unknown key '{section}.{key}' (given as {cli[top]}){guess}")
            continue
        if top in cli:  # a flag: named as typed
            inner = key[len(top) + 1 :]
            typed = "" if error["type"] in _OWN_MESSAGES else f" (got {_as_typed(error.get('input'))})"
            problems.append(f"{cli[top]}{f' (item {inner})' if inner else ''}: {message}{typed}")
            continue
        origin = str(path) if top in from_file else f"{path} (not set)"
        in_file = in_file or top in from_file
        if error["type"] == "extra_forbidden":
            parent = "".join(f"{p}." for p in loc[:-1])
            guess = _did_you_mean(str(loc[-1]), _fields_at(model, loc[:-1]), prefix=f"{section}.{parent}")
            problems.append(f"unknown key '{section}.{key}' in {origin}{guess}")
        elif error["type"] == "literal_error":
            problems.append(f"'{section}.{key}' in {origin}: {message}")
        else:
            problems.append(f"'{section}.{key}' in {origin}: {message} (got {error.get('input')!r})")
    advice = "Fix the value or remove the key." if in_file else "Fix the value."
    return "invalid parameters: " + "; ".join(problems) + ". " + advice


#: Error types whose message already shows the value (a croptrail validator's, a choice's).
_OWN_MESSAGES = ("literal_error", "value_error", "assertion_error")


def _as_typed(value: Any) -> str:
    """A flag's value as the user typed it (a list as a,b)."""
    if isinstance(value, list | tuple):
        return ",".join(str(v) for v in value)
    return str(value)


def matrix_seeds(section: str, value: str | None, params_path: Path | None) -> list[int] | None:
    """``--seeds 0,1,2``; not given: params ``<section>.seeds``, else params train.seeds (the DVC matrix's), else
    None (the section's default)."""
    if value is not None:
        try:
            return [int(v) for v in value.split(",") if v.strip()]
        except ValueError:
            raise ParamsError(f"--seeds {value!r}: give comma-separated integers, e.g. 0,1,2.") from None
    values, _ = read_params(params_path)
    if "seeds" in (values.get(section) or {}):
        return None
    seeds = (values.get("train") or {}).get("seeds")
    return list(seeds) if isinstance(seeds, list) else None


def store_preset(
    command: str,
    flag: str | None,
    params_path: Path | None,
    raw: str | None,
    *,
    flag_name: str = "--preset",
    choose: bool = False,
) -> str | None:
    """The preset a command runs with: ``--preset`` (or the params file's ``<command>.preset``), else the one the
    raw store records (``raw.zarr``'s setup, written by extract), else None (the command's own default).

    Data given by paths is then trained, scored and reported as what it is; a preset given that contradicts the
    store is refused with both named, before any work. With ``choose`` (train, evaluate: the preset sets fusion
    levels and metric), a store whose classes extract matched to neither preset is refused until the user
    chooses: ``--preset``, or for train both ``train.levels`` and ``train.monitor`` given explicitly."""
    from data_schema.errors import StoreError
    from data_schema.raw import RawStore

    given = param_value(command, "preset", params_path, flag)
    raw_path = raw if raw is not None else param_value(command, "raw", params_path)
    if raw_path is None:
        raw_path = preset_store(str(given or DEFAULT_PRESET), "raw")
    try:
        setup = RawStore.open(raw_path).setup
    except StoreError:
        return str(given) if given is not None else None  # the stage reports a missing or bad store itself
    if given is not None and setup.preset is not None and given != setup.preset:
        where = flag_name if flag is not None else f"params {command}.preset"
        raise ParamsError(
            f"{where} is {given!r}, but {raw_path} holds {setup.preset!r} data (extract recorded it from the "
            f"{setup.source}): the {given} setup (fusion levels, metric, reports) would be wrong for it. Leave "
            f"{where} out to use the store's {setup.preset!r}, or point --raw at a {given} store."
        )
    if given is not None:
        return str(given)
    explicit = command == "train" and param_value(command, "levels", params_path) is not None
    explicit = explicit and param_value(command, "monitor", params_path) not in (None, "auto")
    if choose and setup.preset is None and setup.source == "none" and not explicit:
        raise ParamsError(
            f"{raw_path} records no preset: extract matched its classes to neither field (SB20-like: fusion levels "
            "of the field UNet, wIoU) nor glasshouse (BUP20-like: mIoU). Choose one: --preset field or --preset "
            "glasshouse"
            + (", or give train.levels and train.monitor (wiou|miou) in a params file" if command == "train" else "")
            + "."
        )
    return setup.preset


def layout_config(
    section: str, model: type[C], params_path: Path | None, overrides: Mapping[str, Any], preset: str | None
) -> C:
    """The config of a stage whose default paths follow the data layout (refine, register, sequences): the preset
    is ``--preset``, else the one the raw store records, else :data:`DEFAULT_PRESET` (so its reports and stores go
    under the store's own preset), then :func:`stage_config`."""
    layout = store_preset(section, preset, params_path, overrides.get("raw")) or DEFAULT_PRESET
    return stage_config(section, model, params_path, overrides, preset=layout)
