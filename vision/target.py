"""The concentric-ring target (docs/config.md, target): colour as a function of radius on its plate.

The band r(k-1)..r(k) (r0 = 0) is black for odd k and white for even k, so the centre disc and the
outermost ring are black; the white plate reaches 1.2 * r_last; beyond it is scene, not target.
Several radii matter physically: one circle seen head-on carries no first-order tilt information,
while the perspective shift of each ring's ellipse centre grows with r^2, so rings of different
radii together measure the tilt (and its sign).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gateway.config import CellConfig

BLACK = 20.0  # grey levels of the printed target under nominal light (8-bit)
WHITE = 220.0
PLATE_FACTOR = 1.2


@dataclass(frozen=True)
class RingTarget:
    """Ring edges in mm (increasing, odd count) and the plate radius."""

    edges_mm: tuple[float, ...]

    @classmethod
    def from_config(cls, cfg: CellConfig) -> RingTarget:
        return cls(tuple(cfg.target.ring_edges_mm))

    @property
    def edges(self) -> np.ndarray:
        return np.asarray(self.edges_mm, float)

    @property
    def plate_mm(self) -> float:
        return PLATE_FACTOR * self.edges_mm[-1]

    def nested(self) -> tuple[RingTarget, ...]:
        """This target and the inner targets it holds, largest first: each prefix of an odd count
        (at least 3) of its edges whose white band outside reaches its own plate (PLATE_FACTOR times
        its last edge) reads in an image as a whole target. At near range, where the outer rings
        leave the image, the largest whose rings are all in it is measured."""
        e = self.edges_mm
        inner = [RingTarget(e[:n]) for n in range(len(e) - 2, 2, -2) if e[n] >= PLATE_FACTOR * e[n - 1]]
        return (self, *inner)

    def dark_inside(self, k: int) -> bool:
        """True when the band just inside edge k (0-based) is black (k even: bands 1, 3, ...)."""
        return k % 2 == 0

    def intensity(self, rho: np.ndarray) -> np.ndarray:
        """Target grey level at radius rho (mm); NaN outside the plate (scene)."""
        band = np.searchsorted(self.edges, rho, side="right")  # 0 inside r1
        value = np.where(band % 2 == 0, BLACK, WHITE)
        return np.where(rho < self.plate_mm, value, np.nan)
