"""Every config key carries a description (the generated configuration reference is built from them)."""

from __future__ import annotations

import typing

from pydantic import BaseModel

from gateway.config import CellConfig


def undescribed(model: type[BaseModel], prefix: str = "") -> list[str]:
    missing = []
    for name, field in model.model_fields.items():
        if not (field.description or "").strip():
            missing.append(prefix + name)
        for arg in (field.annotation, *typing.get_args(field.annotation)):
            for inner in (arg, *typing.get_args(arg)):
                if isinstance(inner, type) and issubclass(inner, BaseModel):
                    missing += undescribed(inner, f"{prefix}{name}.")
    return missing


def test_every_config_key_has_a_description():
    assert undescribed(CellConfig) == []
