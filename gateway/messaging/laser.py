"""Laser service messages: raw readings in (`cell/<id>/laser/raw`), normals out (`cell/<id>/laser/normal`).

LaserRaw (from the simulator or a sensor driver):
  stamp, seq; readings_mm: [l1, l2, l3, l4] in mm, null for a sensor with no reading
  (out of range, no return).
LaserNormal (from the laser service), stamped with the readings' stamp:
  stamp, seq; raw_seq: seq of the LaserRaw it was computed from;
  normal: [nx, ny, nz] unit, in the tool frame, toward the tool (nz < 0), null if none could be made;
  tilt_deg: angle between +Z_tool and -normal; residual_mm: RMS distance of the spots from the
  least-squares plane; model_residual_mm: the same for the method's model; point_mm: the drilling
  point (tool axis on the surface) in the tool frame; valid and reason ("ok" or why not); method.
"""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import Field, model_validator

from .schema import Message

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]


class LaserRaw(Message):
    """Four laser readings (mm), null where a sensor has none."""

    readings_mm: Annotated[list[FiniteFloat | None], Field(min_length=4, max_length=4)]


class LaserNormal(Message):
    """A measured surface normal in the tool frame; see the module docstring for the fields."""

    raw_seq: Annotated[int, Field(ge=0)] | None = None
    normal: Vec3 | None
    tilt_deg: Annotated[float, Field(ge=0, le=180, allow_inf_nan=False)] | None
    residual_mm: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None
    valid: bool
    reason: str
    method: str
    model_residual_mm: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = None
    point_mm: Vec3 | None = None

    @model_validator(mode="after")
    def _valid_has_unit_normal(self) -> LaserNormal:
        if self.normal is not None:
            norm = math.sqrt(sum(c * c for c in self.normal))
            if abs(norm - 1.0) > 1e-6:
                raise ValueError(f"normal must be a unit vector, |n| = {norm:.6f}")
            if self.normal[2] > 0:
                raise ValueError("normal must point toward the tool (nz <= 0)")
        if self.valid and (self.normal is None or self.tilt_deg is None or self.point_mm is None):
            raise ValueError("a valid normal needs normal, tilt_deg and point_mm")
        return self
