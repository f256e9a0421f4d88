"""`kinematics:` section: geometry of the lift-and-tilt mechanism and the tool offset."""

from __future__ import annotations

from pydantic import Field, model_validator

from .base import PositiveFloat, Section, Vec3


class KinematicsConfig(Section):
    """Geometry of the 5-axis pose platform (docs/conventions.md, paper 000 section 1)."""

    L_mm: PositiveFloat = Field(description="Short link length L (the long link is 2L), mm.")
    B0_mm: PositiveFloat = Field(
        description="Horizontal distance from a slider's home to its short link's fixed pivot, mm (< 2 L)."
    )
    S_mm: PositiveFloat = Field(
        description="Horizontal distance between the supports A1 (rear) and A2 (front), mm."
    )
    tool_offset_mm: Vec3 = Field(description="Target centre in the turntable frame [tx, ty, tz], mm.")

    @model_validator(mode="after")
    def _b0_inside_reach(self) -> KinematicsConfig:
        if self.B0_mm >= 2.0 * self.L_mm:
            raise ValueError(
                f"B0_mm ({self.B0_mm}) must be < 2 * L_mm ({2.0 * self.L_mm}): the long link cannot reach"
            )
        return self
