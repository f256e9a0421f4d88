"""The cell configuration: one loader used by every component.

>>> from gateway.config import load_config
>>> cfg = load_config("config/cell.yaml")
>>> cfg.axes["B1"].max
"""

from .axes import AXIS_NAMES, AXIS_UNITS, AxesConfig, AxisConfig
from .cell import CellConfig
from .loader import DEFAULT_CONFIG, PROJECT_CONFIG_DIR, ConfigError, config_from_dict, load_config

__all__ = [
    "AXIS_NAMES",
    "AXIS_UNITS",
    "DEFAULT_CONFIG",
    "PROJECT_CONFIG_DIR",
    "AxesConfig",
    "AxisConfig",
    "CellConfig",
    "ConfigError",
    "config_from_dict",
    "load_config",
]
