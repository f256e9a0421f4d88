"""Joint space: per-axis travel limits and encoder-count scaling, kept apart from the Cartesian model."""

from __future__ import annotations

import numpy as np

from gateway.config import AXIS_NAMES, AXIS_UNITS, AxesConfig

from .errors import AxisLimitError, KinematicsError

INT32 = (-(2**31), 2**31 - 1)
LIMIT_TOLERANCE = 1e-9
"""Axis units. IK round-off at a travel end (e.g. -1e-13 mm for a slider at home) is not a violation."""


class JointSpace:
    """Limits and scaling of the five axes, as arrays in AXIS_NAMES order."""

    def __init__(self, axes: AxesConfig):
        self.names = AXIS_NAMES
        self.units = tuple(AXIS_UNITS[n] for n in AXIS_NAMES)
        self.lower = np.array([axes[n].min for n in AXIS_NAMES])
        self.upper = np.array([axes[n].max for n in AXIS_NAMES])
        self.vmax = np.array([axes[n].vmax for n in AXIS_NAMES])
        self.amax = np.array([axes[n].amax for n in AXIS_NAMES])
        self.jmax = np.array([axes[n].jmax for n in AXIS_NAMES])
        self.counts_per_unit = np.array([axes[n].counts_per_unit for n in AXIS_NAMES])

    def check(self, q: np.ndarray) -> None:
        """Raise AxisLimitError for the first axis value (..., 5) outside [min, max]."""
        q = np.asarray(q, dtype=float)
        bad = (q < self.lower - LIMIT_TOLERANCE) | (q > self.upper + LIMIT_TOLERANCE)
        if not bad.any():
            return
        flat = bad.reshape(-1, 5)
        row = int(np.flatnonzero(flat.any(axis=1))[0])
        col = int(np.flatnonzero(flat[row])[0])
        value = float(q.reshape(-1, 5)[row, col])
        is_low = value < self.lower[col]
        raise AxisLimitError(
            self.names[col],
            value,
            float(self.lower[col] if is_low else self.upper[col]),
            "min" if is_low else "max",
            self.units[col],
            index=row if q.ndim > 1 else None,
        )

    def to_counts(self, q: np.ndarray) -> np.ndarray:
        """Axis values (..., 5) in mm/deg to integer encoder counts: round(value * counts_per_unit)."""
        q = np.asarray(q, dtype=float)
        if not np.isfinite(q).all():
            raise KinematicsError("axis values contain NaN or infinity; nothing is converted to counts")
        counts = np.rint(q * self.counts_per_unit)
        if (counts < INT32[0]).any() or (counts > INT32[1]).any():
            raise KinematicsError("axis value exceeds the 32-bit count range of 0x607A")
        return counts.astype(np.int64)

    def from_counts(self, counts) -> np.ndarray:
        """Integer encoder counts (..., 5) to axis values in mm/deg."""
        return np.asarray(counts, dtype=float) / self.counts_per_unit
