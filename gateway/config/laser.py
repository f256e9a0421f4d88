"""`laser:` section: the four laser displacement sensors and their calibration file."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from .base import PositiveFloat, Section, Vec3


class LaserSensorConfig(Section):
    """Nominal mounting of one sensor in the tool frame (used by the simulator and the pose planner).

    origin_mm: beam origin p_i, mm. direction: beam direction u_i (normalized on use).
    """

    origin_mm: Vec3
    direction: Vec3


class LaserConfig(Section):
    """Laser normal measurement.

    sensors: the four sensors' nominal layout.
    calibration: path of the CAL.json written by `cellgate laser calibrate` (relative to the config file).
    range_mm: [near, far] measuring range of each sensor along its beam, mm.
    """

    sensors: Annotated[list[LaserSensorConfig], Field(min_length=4, max_length=4)]
    calibration: str | None = None
    range_mm: Annotated[list[PositiveFloat], Field(min_length=2, max_length=2)] = Field(
        default_factory=lambda: [80.0, 160.0]
    )
