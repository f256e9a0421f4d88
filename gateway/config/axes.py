"""`axes:` section: one entry per axis X, Y, B1, B2, C with node id, scaling and limits."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, ValidationInfo, field_validator, model_validator

from .base import NodeId, PositiveFloat, Section

AXIS_NAMES: tuple[str, ...] = ("X", "Y", "B1", "B2", "C")
"""Axis order used everywhere: arrays of axis values are in this order."""

AXIS_UNITS: dict[str, str] = {"X": "mm", "Y": "mm", "B1": "mm", "B2": "mm", "C": "deg"}

Finite = Annotated[float, Field(allow_inf_nan=False)]


class AxisConfig(Section):
    """One servo axis. Units are the axis unit (mm or deg), per second for rates."""

    node_id: NodeId = Field(description="CANopen node id of the axis drive (1..127).")
    counts_per_unit: PositiveFloat = Field(
        description="Encoder counts per mm or per degree at the load: counts = round(value * it)."
    )
    min: Finite = Field(description="Lower software travel limit, axis unit.")
    max: Finite = Field(description="Upper software travel limit, axis unit (> min).")
    vmax: PositiveFloat = Field(description="Velocity limit, axis unit/s.")
    amax: PositiveFloat = Field(description="Acceleration limit, axis unit/s^2.")
    jmax: PositiveFloat = Field(description="Jerk limit, axis unit/s^3.")
    following_error_window: PositiveFloat = Field(
        1.0, description="Largest allowed |commanded - actual|, axis unit (written to 0x6065)."
    )

    @field_validator("max")
    @classmethod
    def _above_min(cls, value: float, info: ValidationInfo) -> float:
        low = info.data.get("min")
        if low is not None and not value > low:
            raise ValueError(f"must be > min ({low})")
        return value


class AxesConfig(Section):
    """The five axes, each required."""

    X: AxisConfig = Field(description="X translation, mm.")
    Y: AxisConfig = Field(description="Y translation, mm.")
    B1: AxisConfig = Field(description="Slider of the rear support A1's scissor, mm.")
    B2: AxisConfig = Field(description="Slider of the front support A2's scissor, mm.")
    C: AxisConfig = Field(description="Turntable, deg.")

    def __getitem__(self, name: str) -> AxisConfig:
        if name not in AXIS_NAMES:
            raise KeyError(f"unknown axis {name!r}; axes are {', '.join(AXIS_NAMES)}")
        return getattr(self, name)

    def __iter__(self):  # type: ignore[override]  # dict-like: iterate axis names
        return iter(AXIS_NAMES)

    def items(self) -> list[tuple[str, AxisConfig]]:
        return [(name, self[name]) for name in AXIS_NAMES]

    @model_validator(mode="after")
    def _unique_nodes(self) -> AxesConfig:
        seen: dict[int, str] = {}
        for name in AXIS_NAMES:
            nid = getattr(self, name).node_id
            if nid in seen:
                raise ValueError(f"{name}.node_id {nid} is already used by axis {seen[nid]}")
            seen[nid] = name
        return self
