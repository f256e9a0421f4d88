"""The gateway daemon: lifecycle and commands (Gateway), its Zenoh face (ZenohService), `cellgate run`.

`Gateway` and `MotionInterface` are imported on first use: `gateway.daemon.client`, which every
operator command imports, must not pull in the planner, the estimator and the CANopen master
(1.2 s on the cell PC, about 12 s inside UML, where a process start also stalls the real-time
processes: its kernel cannot preempt).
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
