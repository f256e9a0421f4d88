"""The lift-and-tilt mechanism: two sliders, two scissor linkages, two supports (paper 000, eqs. 1-6).

A slider at x (from home) lifts its support by

    z(x) = sqrt((2L)^2 - (B0 - x)^2) - sqrt((2L)^2 - B0^2)            (eqs. 1, 2)
    x(z) = B0 - sqrt((2L)^2 - (sqrt((2L)^2 - B0^2) + z)^2)            (eqs. 4, 5)

and the platform pitch is theta = atan((z1 - z2) / S) (eq. 3), with A1 the rear support (slider B1)
and A2 the front one (slider B2). Positive theta lowers the front. The paper's eq. 6 as printed has
the opposite sign; cellgate follows eq. 3.

The inverse is taken on the branch x <= B0 (the long link leaning toward its pivot), which is the
whole travel of a real slider; reaching beyond it is a WorkspaceError, never a NaN.
Every method takes a float (one pose, `ops=SCALAR`) or a numpy array (`ops=VECTOR`).
"""

from __future__ import annotations

import math

import numpy as np

from .errors import WorkspaceError
from .ops import SCALAR, VECTOR, any_true, first_true, pick


class ScissorLift:
    """Geometry of one lift-and-tilt stage; all lengths in mm."""

    def __init__(self, L_mm: float, B0_mm: float, S_mm: float):
        if not 0 < B0_mm < 2 * L_mm:
            raise ValueError(f"B0 ({B0_mm} mm) must be in (0, 2L = {2 * L_mm} mm)")
        self.L = float(L_mm)
        self.B0 = float(B0_mm)
        self.S = float(S_mm)
        self.reach = 2.0 * self.L
        self.h0 = math.sqrt(self.reach**2 - self.B0**2)
        """Support height above the long link's foot with the slider home."""
        self.z_max = self.reach - self.h0
        """Largest lift, with the long link vertical (slider at x = B0)."""

    def height(self, x, axis: str = "B1", ops=VECTOR):
        """Support lift z (mm) for slider travel x (mm), eqs. 1, 2."""
        span = self.B0 - x
        bad = abs(span) > self.reach
        if any_true(bad):
            i = first_true(bad)
            xv = pick(x, i)
            raise WorkspaceError(
                f"{axis} = {xv:.4f} mm puts the slider {abs(self.B0 - xv):.4f} mm from its pivot, "
                f"beyond the long link 2L = {self.reach:.4f} mm",
                axis=axis,
                index=i,
            )
        return ops.sqrt(self.reach**2 - span * span) - self.h0

    def slider(self, z, axis: str = "B1", ops=VECTOR):
        """Slider travel x (mm) that lifts its support by z (mm), eqs. 4, 5."""
        w = self.h0 + z
        bad = (w > self.reach) | (w < 0.0)
        if any_true(bad):
            i = first_true(bad)
            raise WorkspaceError(
                f"{axis}: support lift {pick(z, i):.4f} mm is outside the scissor's reach "
                f"[{-self.h0:.4f}, {self.z_max:.4f}] mm",
                axis=axis,
                index=i,
            )
        return self.B0 - ops.sqrt(self.reach**2 - w * w)

    def dslider_dz(self, z) -> np.ndarray:
        """dx/dz of eqs. 4, 5: unbounded as the long link nears vertical (loss of lift authority)."""
        w = self.h0 + np.asarray(z, dtype=float)
        return w / np.sqrt(self.reach**2 - w**2)

    def pitch(self, z1, z2, ops=VECTOR):
        """Platform pitch theta (rad) from the rear and front support lifts, eq. 3."""
        return ops.atan((z1 - z2) / self.S)

    def supports(self, z, theta, ops=VECTOR):
        """Rear and front support lifts (z1, z2) for platform height z and pitch theta (rad)."""
        half = (0.5 * self.S) * ops.tan(theta)
        return z + half, z - half


__all__ = ["SCALAR", "VECTOR", "ScissorLift"]
