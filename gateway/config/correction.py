"""`correction:` section: how vision measurements correct the running trajectory (docs/trajectory.md)."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from .base import PositiveFloat, Section


class CorrectionConfig(Section):
    """Online correction from the fused nacelle estimate (gateway.estimator), and the final alignment."""

    threshold_mm: PositiveFloat = Field(
        0.05, description="A correction goes out when the estimate would move the path's end this far, mm."
    )
    threshold_deg: PositiveFloat = Field(0.005, description="... or turn the path's end by this much, deg.")
    significance: Annotated[float, Field(ge=0, le=10)] = Field(
        3.0,
        description="... and only when the estimate lies this many of its sigmas away from the correction "
        "already applied in some parameter: no steering on noise (0: off).",
    )
    max_step_mm: PositiveFloat = Field(
        5.0, description="Largest correction step (about the current target), mm."
    )
    max_step_deg: PositiveFloat = Field(0.5, description="Largest correction step in angle, deg.")
    max_total_mm: PositiveFloat = Field(15.0, description="Largest accumulated position correction, mm.")
    max_total_deg: PositiveFloat = Field(1.0, description="Largest accumulated angle correction, deg.")
    max_age_s: PositiveFloat = Field(
        0.5, description="Measurements older than this (by their stamp) are rejected as stale, s."
    )
    silence_s: PositiveFloat = Field(
        2.0,
        description="No vision pose for this long while a job runs is logged and recorded once "
        "(`vision_silent`): the job goes on, on the estimate it has, and no correction is made without "
        "new poses, s.",
    )
    max_future_s: PositiveFloat = Field(
        0.05, description="Measurements stamped further than this after now are rejected (clock trouble), s."
    )
    max_jump_mm: PositiveFloat = Field(
        25.0,
        description="A measurement this far from where the plan believed the target is implausible (a wrong "
        "detection) and rejected before it reaches the estimator, mm.",
    )
    max_jump_deg: PositiveFloat = Field(2.0, description="The same in angle, deg.")
    prior_mm: PositiveFloat = Field(
        10.0,
        description="1 sigma of the calibration itself: the estimator's prior on the nacelle position, mm.",
    )
    prior_deg: PositiveFloat = Field(1.0, description="1 sigma of the calibration's pitch and yaw, deg.")
    outlier_p: Annotated[float, Field(gt=0, lt=0.5)] = Field(
        0.001,
        description="A measurement whose innovation has a chi-square probability below this against the "
        "estimate is an outlier and refused.",
    )
    model_floor: Annotated[float, Field(ge=0, le=10)] = Field(
        0.5,
        description="Model error added in quadrature to each pose's own sigma, as a share of the range "
        "model (gateway.estimator.default_sigma): a fit's sigma counts image noise only, not lens, target "
        "print or renderer errors.",
    )
    stamp_sigma_ms: Annotated[float, Field(ge=0, le=100)] = Field(
        1.0,
        description="1 sigma of an image's stamp against the drives' SYNC clock, ms; times the target's "
        "speed at the stamp, it is added to each pose's sigma.",
    )
    min_poses: Annotated[int, Field(ge=1, le=100)] = Field(
        3, description="Agreeing measurements needed before the estimate steers the plan."
    )
    final_align: bool = Field(
        True,
        description="After the path, align once at rest: average the poses of a dwell, correct with a small "
        "jerk-limited move, repeat.",
    )
    final_mm: PositiveFloat = Field(0.1, description="The final alignment stops within this of the goal, mm.")
    final_deg: PositiveFloat = Field(0.01, description="... and within this angle of it, deg.")
    final_dwell_s: PositiveFloat = Field(
        1.0, description="How long each dwell of the final alignment lasts, s."
    )
    final_max_moves: Annotated[int, Field(ge=0, le=20)] = Field(
        3, description="Most moves of the final alignment."
    )
