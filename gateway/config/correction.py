"""`correction:` section: how vision measurements correct the running trajectory (docs/trajectory.md)."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from .base import PositiveFloat, Section


class CorrectionConfig(Section):
    """Online correction bounds.

    threshold_mm, threshold_deg: deviation below which no correction is applied.
    max_step_mm, max_step_deg: largest correction accepted from one measurement.
    max_total_mm, max_total_deg: largest accumulated correction.
    max_age_s: measurements older than this (by their stamp) are rejected as stale.
    max_future_s: measurements stamped further than this after "now" are rejected (clock trouble), s.
    max_jump_mm, max_jump_deg: a deviation beyond these is implausible (a wrong detection) and rejected.
    agree_mm, agree_deg: a measurement is applied only if the nacelle pose it implies agrees
      within these (at the current target) with those of the agree_count - 1 measurements before
      it, mm and deg; agree_count = 1 applies every measurement on its own.
    agree_count: how many successive measurements must agree before the newest is applied.
    """

    threshold_mm: PositiveFloat = 0.2
    threshold_deg: PositiveFloat = 0.02
    max_step_mm: PositiveFloat = 5.0
    max_step_deg: PositiveFloat = 0.5
    max_total_mm: PositiveFloat = 15.0
    max_total_deg: PositiveFloat = 1.0
    max_age_s: PositiveFloat = 0.5
    max_future_s: PositiveFloat = 0.05
    max_jump_mm: PositiveFloat = 25.0
    max_jump_deg: PositiveFloat = 2.0
    agree_mm: PositiveFloat = 0.5
    agree_deg: PositiveFloat = 0.1
    agree_count: Annotated[int, Field(ge=1, le=20)] = 3
