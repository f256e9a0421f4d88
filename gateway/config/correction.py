"""`correction:` section: how vision measurements correct the running trajectory (BRIEF section 4)."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from .base import PositiveFloat, Section


class CorrectionConfig(Section):
    """Online correction from the fused nacelle estimate (gateway.estimator), and the final alignment.

    threshold_mm, threshold_deg: a correction goes out when the estimate would move the path's end
      by at least one of these.
    max_step_mm, max_step_deg: largest correction step (about the current target).
    max_total_mm, max_total_deg: largest accumulated correction.
    max_age_s: measurements older than this (by their stamp) are rejected as stale.
    max_future_s: measurements stamped further than this after "now" are rejected (clock trouble), s.
    max_jump_mm, max_jump_deg: a measurement this far from where the plan believes the target is
      implausible (a wrong detection) and rejected before it reaches the estimator.
    prior_mm, prior_deg: 1-sigma of the calibration itself (the estimator's prior on the nacelle).
    outlier_p: a measurement whose innovation has a chi-square probability below this against the
      estimate is an outlier and refused.
    min_poses: agreeing measurements needed before the estimate steers the plan.
    final_align: after the path, align once at rest (average the poses of a dwell, correct with a
      small jerk-limited move, repeat).
    final_mm, final_deg: the final alignment stops when the target is within these of the goal.
    final_dwell_s: how long each dwell of the final alignment collects poses, s.
    final_max_moves: most moves of the final alignment.
    """

    threshold_mm: PositiveFloat = 0.05
    threshold_deg: PositiveFloat = 0.005
    max_step_mm: PositiveFloat = 5.0
    max_step_deg: PositiveFloat = 0.5
    max_total_mm: PositiveFloat = 15.0
    max_total_deg: PositiveFloat = 1.0
    max_age_s: PositiveFloat = 0.5
    max_future_s: PositiveFloat = 0.05
    max_jump_mm: PositiveFloat = 25.0
    max_jump_deg: PositiveFloat = 2.0
    prior_mm: PositiveFloat = 10.0
    prior_deg: PositiveFloat = 1.0
    outlier_p: Annotated[float, Field(gt=0, lt=0.5)] = 0.001
    min_poses: Annotated[int, Field(ge=1, le=100)] = 3
    final_align: bool = True
    final_mm: PositiveFloat = 0.1
    final_deg: PositiveFloat = 0.01
    final_dwell_s: PositiveFloat = 1.0
    final_max_moves: Annotated[int, Field(ge=0, le=20)] = 3
