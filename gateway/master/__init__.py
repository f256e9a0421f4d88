"""CANopen master of the axis drives (python canopen: RemoteNode/BaseNode402, SDO, PDO, NMT, EMCY)."""

from .layout import LAYOUTS, PdoLayout, PdoSpec
from .master import NMT_STATES, AxisLink, Emergency, Master, MasterError, drive_state

__all__ = [
    "LAYOUTS",
    "NMT_STATES",
    "AxisLink",
    "Emergency",
    "Master",
    "MasterError",
    "PdoLayout",
    "PdoSpec",
    "drive_state",
]
