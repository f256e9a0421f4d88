"""Shared pieces of the config schema: the strict base model and small field types.

Every section is a frozen pydantic model that rejects unknown keys, so a typo in the YAML
is an error naming the key instead of a silently ignored setting.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["NodeId", "NonNegativeFloat", "Port", "PositiveFloat", "Section", "Vec3"]


class Section(BaseModel):
    """Base of every config section: strict keys, immutable, no type coercion from strings."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Port = Annotated[int, Field(ge=1, le=65535)]
NodeId = Annotated[int, Field(ge=1, le=127)]
Vec3 = Annotated[list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=3, max_length=3)]
