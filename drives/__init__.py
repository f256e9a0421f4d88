"""Simulated CiA 402 servo drives on CANopen (python canopen LocalNode).

`DriveSet(cfg, bus)` runs one `SimDrive` per configured axis on one python-can bus, in-process
(python-can `virtual`) or as the `cellgate drives` process (SocketCAN vcan0 or the virtual bus).
"""

from .cia402 import State, StateMachine
from .drive import ERROR_NAMES, SimDrive
from .driveset import DriveSet, eds_path
from .motor import Motor, Profile

__all__ = [
    "ERROR_NAMES",
    "DriveSet",
    "Motor",
    "Profile",
    "SimDrive",
    "State",
    "StateMachine",
    "eds_path",
]
