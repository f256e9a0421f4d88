"""The real-time loop's states: one enum shared by the loop, the run record, the Zenoh schema and the CLI.

A StrEnum, so a state compares equal to its name (`state == "IDLE"`), is JSON as that name, and
its position in `LoopState` is its index in the run record's `state` column.
"""

from __future__ import annotations

from enum import StrEnum


class LoopState(StrEnum):
    DISABLED = "DISABLED"
    """Drives not enabled (before activate, after deactivate)."""
    ENABLING = "ENABLING"
    """The CiA 402 enable sequence runs; every axis is streamed its actual position."""
    IDLE = "IDLE"
    """Every axis enabled and holding."""
    RUNNING = "RUNNING"
    """A job plays."""
    MOVING = "MOVING"
    """A point-to-point move plays."""
    PAUSING = "PAUSING"
    """A job or move ramps to a stop on its path."""
    PAUSED = "PAUSED"
    STOPPING = "STOPPING"
    """An abort ramps to a stop on the path."""
    FAULT = "FAULT"
    """A fault stopped every axis along the path; `reset` clears it."""
    DISABLING = "DISABLING"
    """The drives are being disabled (leaving OPERATION ENABLED is no fault now)."""


STATES: tuple[str, ...] = tuple(s.value for s in LoopState)
"""State names in record order (the run record's `state` column is an index into it)."""

MOTION_STATES = (LoopState.RUNNING, LoopState.MOVING, LoopState.PAUSING, LoopState.STOPPING)
"""States in which a plan streams."""
