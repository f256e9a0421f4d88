"""Reading and validating the cell config: every error is one line naming the key path."""

from __future__ import annotations

import difflib
import types
import typing
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from gateway.errors import CellgateError

from .cell import CellConfig
from .data import data_dir

PROJECT_CONFIG_DIR = data_dir()
DEFAULT_CONFIG = PROJECT_CONFIG_DIR / "cell.yaml"


class ConfigError(CellgateError, ValueError):
    """A config file that cannot be used; the message is one line naming the file and key."""


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> CellConfig:
    """Load and validate a cell config file (default: the project's config/cell.yaml).

    `overrides` is merged over the file's content (nested dicts merge key by key), for tests and
    command-line options; it is validated like the file itself.
    """
    file = Path(path) if path is not None else DEFAULT_CONFIG
    try:
        text = file.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{file}: cannot read config: {exc.strerror or exc}") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 1}:{mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{file}{where}: YAML syntax error: {problem}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{file}: the config must be a YAML mapping of sections, got {type(data).__name__}")
    if overrides:
        data = _merged(data, overrides)
    return config_from_dict(data, source=file)


def config_from_dict(data: dict[str, Any], source: Path | str = "<config>") -> CellConfig:
    """Validate an already parsed config mapping."""
    try:
        cfg = CellConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{source}: {describe_validation_error(exc, CellConfig)}") from exc
    cfg._base_dir = Path(source).resolve().parent if source != "<config>" else Path.cwd()
    return cfg


def describe_validation_error(exc: ValidationError, model: type[BaseModel]) -> str:
    """The first problem of a pydantic error as `key.path: what is wrong`, plus how many more."""
    errors = exc.errors(include_url=False)
    first = errors[0]
    loc = tuple(first["loc"])
    key = ".".join(str(p) for p in loc) or "<root>"
    kind = first["type"]
    if kind == "missing":
        msg = "required key is missing"
    elif kind == "extra_forbidden":
        allowed = _field_names(model, loc[:-1])
        close = difflib.get_close_matches(str(loc[-1]), allowed, n=1)
        hint = (
            f"; did you mean {close[0]!r}?"
            if close
            else (f"; allowed: {', '.join(allowed)}" if allowed else "")
        )
        msg = f"unknown key{hint}"
    else:
        msg = first["msg"].removeprefix("Value error, ")
        if "input" in first and kind.endswith(("_type", "_parsing")):
            msg += f" (got {first['input']!r})"
    more = f" (and {len(errors) - 1} more problem{'s' if len(errors) > 2 else ''})" if len(errors) > 1 else ""
    return f"{key}: {msg}{more}"


def _field_names(model: type[BaseModel], loc: tuple) -> list[str]:
    """Field names of the sub-model found at `loc` under `model` (empty if it is not a model)."""
    current: Any = model
    for part in loc:
        if isinstance(part, int):
            continue
        current = _model_of(current)
        if current is None or part not in current.model_fields:
            return []
        current = current.model_fields[part].annotation
    current = _model_of(current)
    return sorted(current.model_fields) if current is not None else []


def _model_of(annotation: Any) -> type[BaseModel] | None:
    """The pydantic model inside an annotation such as `Model`, `Model | None` or `list[Model]`."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    if typing.get_origin(annotation) in (typing.Union, types.UnionType, list, typing.Annotated):
        for arg in typing.get_args(annotation):
            found = _model_of(arg)
            if found is not None:
                return found
    return None


def _merged(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out
