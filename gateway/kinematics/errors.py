"""Kinematics errors: each names the axis, the value and the limit, never a NaN or a silent clamp."""

from __future__ import annotations

from gateway.errors import CellgateError


class KinematicsError(CellgateError, ValueError):
    """A pose or axis vector that the platform cannot take."""

    def __init__(self, message: str, axis: str | None = None, index: int | None = None):
        where = f" (point {index})" if index is not None else ""
        super().__init__(message + where)
        self.axis = axis
        self.index = index


class WorkspaceError(KinematicsError):
    """Outside the mechanism's reach: a square root's domain, or a pitch beyond +-90 degrees."""


class AxisLimitError(KinematicsError):
    """Reachable by the mechanism but beyond an axis's configured travel."""

    def __init__(self, axis: str, value: float, limit: float, side: str, unit: str, index: int | None = None):
        super().__init__(
            f"{axis} = {value:.4f} {unit} is beyond its {side} limit {limit:.4f} {unit}",
            axis=axis,
            index=index,
        )
        self.value = value
        self.limit = limit
        self.side = side
