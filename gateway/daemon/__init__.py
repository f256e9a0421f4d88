"""The gateway daemon: lifecycle and commands (Gateway), its Zenoh face (ZenohService), `cellgate run`.

`Gateway` and `MotionInterface` are imported on first use: `gateway.daemon.client`, which every
operator command imports, must not pull in the planner, the estimator and the CANopen master
(916 more modules, 1.2 s of a command's start on this machine, seconds more inside UML).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .gateway import Gateway, MotionInterface

__all__ = ["Gateway", "MotionInterface"]


def __getattr__(name: str):
    if name in __all__:
        return getattr(importlib.import_module(".gateway", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
