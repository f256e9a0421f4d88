"""`drives:` section: the simulated CiA 402 drives' motor model (used by `cellgate drives`)."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from .base import PositiveFloat, Section


class DrivesConfig(Section):
    """Simulated drive behaviour (per-axis scaling and limits come from `axes:`)."""

    eds: str = Field(
        "drive.eds",
        description="Path of the drive EDS (relative to the config file; default: config/drive.eds).",
    )
    following_lag_s: PositiveFloat = Field(
        0.01, description="Time constant of each drive's position loop (the following lag), s."
    )
    sync_loss_periods: Annotated[int, Field(ge=1, le=1000)] = Field(
        50,
        description="SYNC periods (0x1006, default cycle_ms) without SYNC, in CSP and operation enabled, "
        "after which a drive faults with 0x8700.",
    )
    heartbeat_ms: Annotated[int, Field(ge=0, le=65535)] = Field(
        100, description="Heartbeat producer period (0x1017) after boot, ms; 0 = no heartbeat until written."
    )
    step_tolerance: Annotated[float, Field(ge=1.0, le=100.0, allow_inf_nan=False)] = Field(
        1.5,
        description="A CSP target step larger than step_tolerance * vmax * cycle (+1 count) faults with "
        "0x8400 (the axis cannot get there in one cycle).",
    )
