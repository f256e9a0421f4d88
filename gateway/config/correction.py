"""`correction:` section: how vision measurements correct the running trajectory (BRIEF section 4)."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from .base import PositiveFloat, Section


class CorrectionConfig(Section):
    """Online correction bounds (BRIEF section 4)."""

    threshold_mm: PositiveFloat = Field(
        0.2, description="Position deviation below which (with the angle's) no correction is applied, mm."
    )
    threshold_deg: PositiveFloat = Field(
        0.02, description="Angle deviation below which (with the position's) no correction is applied, deg."
    )
    max_step_mm: PositiveFloat = Field(
        5.0, description="Largest position correction accepted from one measurement, mm."
    )
    max_step_deg: PositiveFloat = Field(
        0.5, description="Largest angle correction accepted from one measurement, deg."
    )
    max_total_mm: PositiveFloat = Field(15.0, description="Largest accumulated position correction, mm.")
    max_total_deg: PositiveFloat = Field(1.0, description="Largest accumulated angle correction, deg.")
    max_age_s: PositiveFloat = Field(
        0.5, description="Measurements older than this (by their stamp) are rejected as stale, s."
    )
    max_future_s: PositiveFloat = Field(
        0.05, description="Measurements stamped further than this after now are rejected (clock trouble), s."
    )
    max_jump_mm: PositiveFloat = Field(
        25.0,
        description="A position deviation beyond this is implausible (a wrong detection) and rejected, mm.",
    )
    max_jump_deg: PositiveFloat = Field(
        2.0, description="An angle deviation beyond this is implausible and rejected, deg."
    )
    agree_mm: PositiveFloat = Field(
        0.5,
        description="A measurement is applied only if the nacelle pose it implies agrees within this "
        "(at the current target) with those of the agree_count - 1 measurements before it, mm.",
    )
    agree_deg: PositiveFloat = Field(0.1, description="The same agreement in angle, deg.")
    agree_count: Annotated[int, Field(ge=1, le=20)] = Field(
        3,
        description="How many agreeing measurements a correction needs; 1 applies each on its own.",
    )


agree_count: Annotated[int, Field(ge=1, le=20)] = 3
