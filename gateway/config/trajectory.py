"""`trajectory:` section: the standard path, the nacelle calibration and the corridor."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from .base import PositiveFloat, Section

Finite = Annotated[float, Field(allow_inf_nan=False)]
Fraction = Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)]
STOP_SHARE = 0.85
"""The share of each axis's amax any plan may use, so that a controlled stop begun in any cycle stays
within amax: the stop's raised-cosine rate ramp (gateway.rt.motion.stop_cycles) adds up to
amax/2 sin(theta) to the plan's own acceleration, which decays with the rate squared; with the plan
at 0.85 amax the sum peaks at 0.99 amax (at 1.0 it would be 1.12)."""


class NacelleConfig(Section):
    """Calibration A_T_B = [R_Z(beta), (x, y, z)] of the nacelle frame B in the platform frame A (eq. 8)."""

    position_mm: Annotated[list[Finite], Field(min_length=3, max_length=3)] = Field(
        description="Origin of frame B in frame A, mm."
    )
    beta_deg: Finite = Field(0.0, description="Rotation of frame B about Z_A, degrees.")


class TrajectoryConfig(Section):
    """Offline trajectory."""

    path: str = Field(description="CSV file of the standard path in frame B (relative to the config file).")
    corridor_mm: PositiveFloat = Field(
        0.5, description="Largest distance the target may leave the Cartesian path, mm."
    )
    nacelle: NacelleConfig = Field(description="Calibration of the nacelle frame B in the platform frame A.")
    velocity_fraction: Fraction = Field(
        0.9,
        description="Share (0, 1] of each axis's vmax the offline plan may use; the rest is the authority "
        "kept for blending in online corrections.",
    )
    acceleration_fraction: Annotated[float, Field(gt=0, le=STOP_SHARE, allow_inf_nan=False)] = Field(
        0.85,
        description="Share (0, 0.85] of each axis's amax the offline plan may use (at most 0.85: a "
        "controlled stop begun in any cycle then stays within amax).",
    )
    jerk_fraction: Fraction = Field(
        0.85, description="Share (0, 1] of each axis's jmax the offline plan may use."
    )
    max_duration_s: PositiveFloat = Field(
        1800.0, description="A plan longer than this is refused (limits too low for the path), s."
    )
    jobs_dir: str | None = Field(
        None,
        description="Directory of the path files a `start` command may name (relative to the config file); "
        "a name outside it and outside the config file's directory is refused. Unset: the config file's "
        "directory only.",
    )
    max_job_bytes: Annotated[int, Field(ge=1, le=1 << 30)] = Field(
        4 << 20, description="Largest path file a `start` command may name, bytes (4 MB: 100 000 points)."
    )
