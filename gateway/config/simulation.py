"""`drives:` section: the simulated CiA 402 drives' motor model (used by `cellgate drives`)."""

from __future__ import annotations

from .base import PositiveFloat, Section


class DrivesConfig(Section):
    """Simulated drive behaviour.

    eds: path of the drive EDS (relative to the config file).
    following_lag_s: time constant of the position loop (the following lag), s.
    sync_loss_periods: periods without SYNC, in CSP and enabled, before the drive faults.
    """

    eds: str = "drive.eds"
    following_lag_s: PositiveFloat = 0.01
    sync_loss_periods: PositiveFloat = 10
