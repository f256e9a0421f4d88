"""The gateway daemon: lifecycle and commands (Gateway), its Zenoh face (ZenohService), `cellgate run`."""

from .gateway import Gateway, MotionInterface

__all__ = ["Gateway", "MotionInterface"]
