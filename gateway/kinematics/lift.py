"""The lift-and-tilt mechanism: two sliders, two scissor linkages, two supports (paper 000, eqs. 1-6).

A slider at x (from home) lifts its support by

    z(x) = sqrt((2L)^2 - (B0 - x)^2) - sqrt((2L)^2 - B0^2)            (eqs. 1, 2)
    x(z) = B0 - sqrt((2L)^2 - (sqrt((2L)^2 - B0^2) + z)^2)            (eqs. 4, 5)

and the platform pitch is theta = atan((z1 - z2) / S) (eq. 3), with A1 the rear support (slider B1)
and A2 the front one (slider B2). Positive theta lowers the front. The paper's eq. 6 as printed has
the opposite sign; cellgate follows eq. 3.

The inverse is taken on the branch x <= B0 (the long link leaning toward its pivot), which is the
whole travel of a real slider; reaching beyond it is a WorkspaceError, never a NaN.
"""

from __future__ import annotations

import numpy as np

from .errors import WorkspaceError

_REAR_FRONT = np.array([1.0, -1.0])


def _first_bad(mask: np.ndarray, axes: tuple[str, str]) -> tuple[int | None, str]:
    """(point index or None for a single pair, axis name) of the first True in a (..., 2) mask."""
    flat = mask.reshape(-1, 2)
    row = int(np.flatnonzero(flat.any(axis=1))[0])
    return (row if mask.ndim > 1 else None), axes[int(np.flatnonzero(flat[row])[0])]


class ScissorLift:
    """Geometry of one lift-and-tilt stage; all lengths in mm."""

    def __init__(self, L_mm: float, B0_mm: float, S_mm: float):
        if not 0 < B0_mm < 2 * L_mm:
            raise ValueError(f"B0 ({B0_mm} mm) must be in (0, 2L = {2 * L_mm} mm)")
        self.L = float(L_mm)
        self.B0 = float(B0_mm)
        self.S = float(S_mm)
        self.reach = 2.0 * self.L
        self.h0 = float(np.sqrt(self.reach**2 - self.B0**2))
        """Support height above the long link's foot with the slider home."""
        self.z_max = self.reach - self.h0
        """Largest lift, with the long link vertical (slider at x = B0)."""

    def heights(self, x, axes: tuple[str, str] = ("B1", "B2")) -> np.ndarray:
        """Support lifts z (mm) for slider travels x (mm), eqs. 1, 2; x is (..., 2) for (B1, B2)."""
        x = np.asarray(x, dtype=float)
        span = self.B0 - x
        bad = np.abs(span) > self.reach
        if bad.any():
            i, axis = _first_bad(bad, axes)
            xv = float(x.reshape(-1, 2)[i or 0, axes.index(axis)])
            raise WorkspaceError(
                f"{axis} = {xv:.4f} mm puts the slider {abs(self.B0 - xv):.4f} mm from its pivot, "
                f"beyond the long link 2L = {self.reach:.4f} mm",
                axis=axis,
                index=i,
            )
        return np.sqrt(self.reach**2 - span**2) - self.h0

    def sliders(self, z, axes: tuple[str, str] = ("B1", "B2")) -> np.ndarray:
        """Slider travels x (mm) that lift the supports by z (mm), eqs. 4, 5; z is (..., 2) for (B1, B2)."""
        z = np.asarray(z, dtype=float)
        w = self.h0 + z
        bad = (w > self.reach) | (w < 0.0)
        if bad.any():
            i, axis = _first_bad(bad, axes)
            zv = float(z.reshape(-1, 2)[i or 0, axes.index(axis)])
            raise WorkspaceError(
                f"{axis}: support lift {zv:.4f} mm is outside the scissor's reach "
                f"[{-self.h0:.4f}, {self.z_max:.4f}] mm",
                axis=axis,
                index=i,
            )
        return self.B0 - np.sqrt(self.reach**2 - w**2)

    def dslider_dz(self, z) -> np.ndarray:
        """dx/dz of eqs. 4, 5: unbounded as the long link nears vertical (loss of lift authority)."""
        w = self.h0 + np.asarray(z, dtype=float)
        return w / np.sqrt(self.reach**2 - w**2)

    def pitch(self, z1, z2) -> np.ndarray:
        """Platform pitch theta (rad) from the rear and front support lifts, eq. 3."""
        return np.arctan((np.asarray(z1, dtype=float) - z2) / self.S)

    def supports(self, z, theta) -> np.ndarray:
        """Rear and front support lifts (..., [z1, z2]) for platform height z and pitch theta (rad)."""
        half = (0.5 * self.S) * np.tan(theta)
        return np.asarray(z)[..., None] + half[..., None] * _REAR_FRONT
