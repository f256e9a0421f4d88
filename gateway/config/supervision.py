"""`gateway:` section: boot, supervision and recording settings of the daemon."""

from __future__ import annotations

from .base import PositiveFloat, Section


class GatewayConfig(Section):
    """Daemon settings.

    boot_timeout_s: how long to wait for every configured node to appear on the bus.
    heartbeat_ms: heartbeat producer period written to each drive (0x1017), ms.
    heartbeat_timeout_ms: consumer timeout for each drive's heartbeat, ms.
    max_bus_load: refuse a configuration whose worst-case bus load exceeds this share (0..1).
    record_dir: directory of the run records (relative to the config file).
    """

    boot_timeout_s: PositiveFloat = 5.0
    heartbeat_ms: PositiveFloat = 100.0
    heartbeat_timeout_ms: PositiveFloat = 300.0
    max_bus_load: PositiveFloat = 0.8
    record_dir: str = "../runs"
