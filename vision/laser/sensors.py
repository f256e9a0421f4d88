"""The laser displacement sensor model (paper 001, eq. 3) and simulated sensors.

Sensor i has an origin p_i and a beam direction u_i in the tool frame; a reading l_i puts the spot
at q_i = p_i + l_i u_i. Internally a missing reading (out of range, no return) is NaN; it never
reaches a fit: the normal estimator refuses it with a reason.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from gateway.config.laser import LaserConfig

from .surfaces import Surface


@dataclass(frozen=True)
class SensorArray:
    """Four (or more) sensors: origins (n, 3) mm, directions (n, 3), range [near, far] mm.

    Directions are kept as given: a calibration by the paper's six-pose method does not make them unit.
    """

    origins: np.ndarray
    directions: np.ndarray
    range_mm: tuple[float, float] = (80.0, 160.0)

    @classmethod
    def nominal(cls, laser: LaserConfig) -> SensorArray:
        """The nominal layout of the config (directions normalized)."""
        o = np.array([s.origin_mm for s in laser.sensors], dtype=float)
        d = np.array([s.direction for s in laser.sensors], dtype=float)
        return cls(o, d / np.linalg.norm(d, axis=1, keepdims=True), tuple(laser.range_mm))

    @property
    def count(self) -> int:
        return len(self.origins)

    def spots(self, readings) -> np.ndarray:
        """Spot positions q_i = p_i + l_i u_i (..., n, 3) for readings (..., n)."""
        readings = np.asarray(readings, dtype=float)
        return self.origins + readings[..., None] * self.directions

    def in_range(self, readings) -> np.ndarray:
        r = np.asarray(readings, dtype=float)
        return np.isfinite(r) & (r >= self.range_mm[0]) & (r <= self.range_mm[1])

    def perturbed(self, mounting_mm: float, mounting_deg: float, rng: np.random.Generator) -> SensorArray:
        """A copy with random mounting errors: origins shifted, directions tilted (unit kept)."""
        o = self.origins + rng.normal(0.0, mounting_mm, self.origins.shape)
        tilt = Rotation.from_rotvec(rng.normal(0.0, np.radians(mounting_deg), self.directions.shape))
        return SensorArray(o, tilt.apply(self.directions), self.range_mm)


@dataclass
class SimulatedSensors:
    """Simulated triangulation sensors: exact beams plus noise, linearity error and range limits.

    noise_mm: 1-sigma reading noise. linearity_fso: peak linearity error as a share of the full scale
    (a smooth, per-sensor fixed error curve, as a real sensor's). Spots on a hole or a fastener head
    (the surface's features) give the spike such a spot gives.
    """

    truth: SensorArray
    noise_mm: float = 0.0
    linearity_fso: float = 0.0
    rng: np.random.Generator | None = None

    @classmethod
    def from_config(cls, laser: LaserConfig, seed: int | None = None) -> SimulatedSensors:
        sim = laser.sim
        rng = np.random.default_rng(sim.seed if seed is None else seed)
        truth = SensorArray.nominal(laser).perturbed(sim.mounting_mm, sim.mounting_deg, rng)
        return cls(truth, sim.noise_mm, sim.linearity_fso, rng)

    def __post_init__(self) -> None:
        if self.rng is None:
            self.rng = np.random.default_rng()
        # Each sensor's linearity curve: a fixed phase, so repeated readings share the same error.
        self._phase = np.linspace(0.0, np.pi, self.truth.count, endpoint=False)

    def exact(self, surface: Surface) -> np.ndarray:
        """Noise-free distances (n,) from each origin to the surface (NaN for a miss)."""
        return surface.intersect(self.truth.origins, self.truth.directions)

    def read(self, surface: Surface) -> np.ndarray:
        """One reading per sensor (n,), mm; NaN where out of range or where no light returns."""
        exact = self.exact(surface)
        spots = self.truth.spots(np.nan_to_num(exact))
        cos = np.abs(np.einsum("ij,ij->i", surface.normal_at(spots), self.truth.directions))
        with np.errstate(invalid="ignore", divide="ignore"):
            r = exact + surface.feature_offsets(spots) / cos
        near, far = self.truth.range_mm
        fso = far - near
        r = r + self.linearity_fso * fso * np.sin(2 * np.pi * (r - near) / fso + self._phase)
        r = r + self.rng.normal(0.0, self.noise_mm, r.shape) if self.noise_mm > 0 else r
        return np.where(self.truth.in_range(r), r, np.nan)
