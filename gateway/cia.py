"""CiA 301 (CANopen) and CiA 402 (drive profile) numbers, shared by the master and the simulated drives.

Where python canopen names a number it is taken from canopen (NMT states and commands, the modes
of operation); the statusword and controlword bits it leaves unnamed are defined here.
"""

from __future__ import annotations

from canopen.nmt import NMT_COMMANDS
from canopen.nmt import NMT_STATES as _CANOPEN_NMT_STATES
from canopen.profiles.p402 import OperationMode

_STATE_CODES = {name: code for code, name in _CANOPEN_NMT_STATES.items()}

# NMT states: the heartbeat byte (0 is the boot-up message).
NMT_STOPPED = _STATE_CODES["STOPPED"]
NMT_OPERATIONAL = _STATE_CODES["OPERATIONAL"]
NMT_PRE_OPERATIONAL = _STATE_CODES["PRE-OPERATIONAL"]
NMT_STATES = {**_CANOPEN_NMT_STATES, 0: "BOOT-UP"}
"""Heartbeat byte -> state name, for messages."""

# NMT commands: the first byte of an NMT frame (COB-ID 0).
NMT_START = NMT_COMMANDS["OPERATIONAL"]
NMT_STOP = NMT_COMMANDS["STOPPED"]
NMT_ENTER_PRE_OPERATIONAL = NMT_COMMANDS["PRE-OPERATIONAL"]
NMT_RESET_NODE = NMT_COMMANDS["RESET"]
NMT_RESET_COMMUNICATION = NMT_COMMANDS["RESET COMMUNICATION"]

# Modes of operation (0x6060 / 0x6061).
MODE_PP = OperationMode.PROFILED_POSITION
MODE_CSP = OperationMode.CYCLIC_SYNCHRONOUS_POSITION

# Statusword (0x6041) bits beyond the state bits 0-6 (canopen's State402 masks decode those).
SW_FAULT = 1 << 3
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_OMS12 = 1 << 12  # CSP: target position followed; PP: set-point acknowledge
SW_OMS13 = 1 << 13  # CSP/PP: following error

# Controlword (0x6040) bits beyond the device-control command in bits 0-3.
CW_FAULT_RESET = 1 << 7
CW_HALT = 1 << 8

SYNC_COUNTER_OVERFLOW = 240
"""The SYNC counter runs 1..240 (CiA 301 0x1019, its largest value); set-points name it (0x2001:1)."""
