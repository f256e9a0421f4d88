"""Calibration pose planner: which plate poses the technician should measure, for a sensor layout.

A well-conditioned calibration needs the plate tilted in every direction and moved over the
stand-off range, with tilt and stand-off varied independently (the origin/direction split of each
beam comes from readings that change while the plane's normal does not). The planner spreads the
tilt over a disc (golden-angle spiral, weighted toward full tilt: the lateral spot
position is fixed by tilt) and the stand-off over the feasible range (an independent
low-discrepancy sequence), keeps every nominal reading inside the measuring range with a margin,
and predicts the condition number and the calibration's standard deviations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .calibration import _condition, predicted_sigmas
from .sensors import SensorArray
from .surfaces import Surface, facing_pose

_GOLDEN_ANGLE_DEG = 180.0 * (3.0 - np.sqrt(5.0))
_PLASTIC = 1.0 / 1.324717957244746  # R2 sequence constant: decorrelated from the golden angle


@dataclass(frozen=True)
class PlatePose:
    """One plate pose: tilt (deg) about the in-plane axis at azimuth (deg from +X_tool), stand-off (mm)
    of the plate on the tool axis, and the nominal readings (mm) the technician should see."""

    tilt_deg: float
    azimuth_deg: float
    standoff_mm: float
    readings_mm: tuple[float, ...]

    def surface(self) -> Surface:
        rot, t = facing_pose(self.standoff_mm, self.tilt_deg, self.azimuth_deg)
        return Surface.plate(rotation=rot, translation=t)


@dataclass(frozen=True)
class Plan:
    poses: tuple[PlatePose, ...]
    condition: float
    spot_sigma_mm: float
    direction_sigma_deg: float


def feasible_standoff(
    sensors: SensorArray, tilt_max_deg: float, margin_mm: float = 2.0
) -> tuple[float, float]:
    """Stand-off interval (mm) where every beam stays in range for every tilt up to tilt_max_deg."""
    near, far = sensors.range_mm
    ok = []
    for z in np.arange(0.5 * near, far, 1.0):
        worst = [
            _readings(sensors, z, t, a)
            for t in (0.0, tilt_max_deg)
            for a in (np.arange(0.0, 360.0, 30.0) if t else (0.0,))
        ]
        r = np.array(worst)
        if np.isfinite(r).all() and r.min() >= near + margin_mm and r.max() <= far - margin_mm:
            ok.append(z)
    if not ok:
        raise ValueError(
            f"no stand-off keeps all beams in range {near:g}-{far:g} mm at {tilt_max_deg:g} deg tilt;"
            " plan less tilt"
        )
    return float(min(ok)), float(max(ok))


def plan_poses(
    sensors: SensorArray,
    count: int = 30,
    tilt_max_deg: float = 20.0,
    noise_mm: float = 0.005,
    working_standoff_mm: float | None = None,
    near_share: float = 0.5,
) -> Plan:
    """`count` plate poses for the nominal `sensors`, with the predicted quality at plane noise noise_mm.

    A share `near_share` of the poses sits within 5 mm of the working stand-off, the rest spans the
    feasible range: the spot at the working stand-off is then interpolated, not extrapolated (its
    variance falls roughly as 1/share), while the spread still fixes the beam direction.
    """
    if count < 6:
        raise ValueError(f"a calibration needs at least 6 poses, asked for {count}")
    lo, hi = feasible_standoff(sensors, tilt_max_deg)
    work = 0.5 * (lo + hi) if working_standoff_mm is None else float(np.clip(working_standoff_mm, lo, hi))
    band = (max(lo, work - 5.0), min(hi, work + 5.0))
    poses = []
    for k in range(count):
        tilt = tilt_max_deg * ((k + 0.5) / count) ** 0.25  # most poses near full tilt
        az = (k * _GOLDEN_ANGLE_DEG) % 360.0
        u = (0.5 + k * _PLASTIC) % 1.0
        if u < near_share:
            z = band[0] + (band[1] - band[0]) * u / near_share
        else:
            z = lo + (hi - lo) * (u - near_share) / (1.0 - near_share)
        poses.append(
            PlatePose(
                float(tilt), float(az), float(z), tuple(float(v) for v in _readings(sensors, z, tilt, az))
            )
        )
    normals = np.array([p.surface().rotation.apply([0.0, 0.0, 1.0]) for p in poses])
    readings = np.array([p.readings_mm for p in poses])
    spot, direction = predicted_sigmas(normals, readings, noise_mm, _readings(sensors, work, 0.0, 0.0))
    cond = max(_condition(normals, readings[:, i]) for i in range(sensors.count))
    return Plan(tuple(poses), float(cond), float(spot.max()), float(direction.max()))


def _readings(sensors: SensorArray, z: float, tilt: float, az: float) -> np.ndarray:
    rot, t = facing_pose(z, tilt, az)
    return Surface.plate(rotation=rot, translation=t).intersect(sensors.origins, sensors.directions)
