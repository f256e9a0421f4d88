"""Trajectory errors: ValueErrors with a one-line message (the CLI maps them to exit status 2)."""

from __future__ import annotations

from gateway.errors import CellgateError


class TrajectoryError(CellgateError, ValueError):
    """A path or a set of limits that cannot be planned."""


class PathError(TrajectoryError):
    """A malformed path file or array: the message names the file, line or point and the column."""
