"""Reading and validating the cell config: every error is one line naming the key path."""

from __future__ import annotations

import difflib
import re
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
        data = yaml.load(text, Loader=StrictLoader)  # StrictLoader is a SafeLoader
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 1}:{mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        kind = "YAML error" if isinstance(exc, yaml.constructor.ConstructorError) else "YAML syntax error"
        raise ConfigError(f"{file}{where}: {kind}: {problem}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{file}: the config must be a YAML mapping of sections, got {type(data).__name__}")
    if overrides:
        data = _merged(data, overrides)
    return config_from_dict(data, source=file)


class StrictLoader(yaml.SafeLoader):
    """yaml.SafeLoader without YAML 1.1's surprises: a key given twice is an error, `1e12` is a
    number (1.1 wants `1.0e+12`), and the integers 1.1 reads in base 8 (`010`) or base 60 (`1:30`)
    are refused with how to write them."""

    def construct_mapping(self, node, deep=False):
        seen: dict = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if isinstance(key, str | int | float | bool) and key in seen:
                raise yaml.constructor.ConstructorError(
                    None,
                    None,
                    f"duplicate key {key!r} (first given on line {seen[key] + 1})",
                    key_node.start_mark,
                )
            if isinstance(key, str | int | float | bool):
                seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)

    def construct_yaml_int(self, node):
        text = str(node.value).replace("_", "").lstrip("+-")
        if len(text) > 1 and text[0] == "0" and text.isdigit():
            raise yaml.constructor.ConstructorError(
                None,
                None,
                f"{node.value} is an octal number in YAML 1.1; write it without the leading 0",
                node.start_mark,
            )
        return self._not_base_60(node) or super().construct_yaml_int(node)

    def construct_yaml_float(self, node):
        return self._not_base_60(node) or super().construct_yaml_float(node)

    @staticmethod
    def _not_base_60(node) -> None:
        if ":" in str(node.value):
            raise yaml.constructor.ConstructorError(
                None,
                None,
                f"{node.value} is a base-60 number in YAML 1.1; write the value itself or quote it",
                node.start_mark,
            )


StrictLoader.add_constructor("tag:yaml.org,2002:int", StrictLoader.construct_yaml_int)
StrictLoader.add_constructor("tag:yaml.org,2002:float", StrictLoader.construct_yaml_float)
# Exponent floats without a dot (1e12, 5E-3): YAML 1.2 and every other reader take them as numbers.
StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float", re.compile(r"^[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+$"), list("-+0123456789")
)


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
    key = ".".join(_key_part(p) for p in loc) or "<root>"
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
            msg += f" (got {_shortened(repr(first['input']))})"
    more = f" (and {len(errors) - 1} more problem{'s' if len(errors) > 2 else ''})" if len(errors) > 1 else ""
    return f"{key}: {msg}{more}"


def _key_part(part) -> str:
    """A key path element as written, or quoted (and shortened) if it is no plain name: a message
    about a sender's key stays one short line whatever the key holds."""
    text = str(part)
    plain = 0 < len(text) <= 40 and text.isprintable() and not any(c.isspace() for c in text)
    return text if plain else _shortened(repr(text))


def _shortened(text: str, limit: int = 60) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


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
