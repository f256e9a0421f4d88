"""`trajectory:` section: the standard path, the nacelle calibration and the corridor."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from .base import PositiveFloat, Section

Finite = Annotated[float, Field(allow_inf_nan=False)]
Fraction = Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)]


class NacelleConfig(Section):
    """Calibration A_T_B = [R_Z(beta), (x, y, z)] of the nacelle frame B in the platform frame A (eq. 8).

    position_mm: origin of frame B in frame A, mm. beta_deg: rotation of B about Z_A, degrees.
    """

    position_mm: Annotated[list[Finite], Field(min_length=3, max_length=3)]
    beta_deg: Finite = 0.0


class TrajectoryConfig(Section):
    """Offline trajectory.

    path: CSV file of the standard path in frame B (relative paths are relative to the config file).
    corridor_mm: largest distance the target may leave the Cartesian path, mm.
    velocity_fraction, acceleration_fraction, jerk_fraction: share (0, 1] of each axis's vmax, amax,
      jmax the offline plan may use; the rest is the authority kept for blending in online corrections.
    max_duration_s: a plan longer than this is refused (limits too low for the path), s.
    """

    path: str
    corridor_mm: PositiveFloat = 0.5
    nacelle: NacelleConfig
    velocity_fraction: Fraction = 0.9
    acceleration_fraction: Fraction = 0.85
    jerk_fraction: Fraction = 0.85
    max_duration_s: PositiveFloat = 1800.0
    jobs_dir: str | None = Field(
        None,
        description="Directory of the path files a `start` command may name (relative to the config file); "
        "a name outside it and outside the config file's directory is refused. Unset: the config file's "
        "directory only.",
    )
    max_job_bytes: Annotated[int, Field(ge=1, le=1 << 30)] = Field(
        4 << 20, description="Largest path file a `start` command may name, bytes (4 MB: 100 000 points)."
    )
