"""`trajectory:` section: the standard path, the nacelle calibration and the corridor."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from .base import PositiveFloat, Section

Finite = Annotated[float, Field(allow_inf_nan=False)]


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
    """

    path: str
    corridor_mm: PositiveFloat = 0.5
    nacelle: NacelleConfig
