"""The CiA 402 power state machine: controlword in, state and statusword bits out.

Pure logic (no CAN, no clock) so it is tested exhaustively on its own. The drive calls
`command(controlword)` on every controlword it receives and `tick(stopped)` once per cycle for
the automatic transitions (quick stop ramp and fault reaction ending at standstill).
"""

from __future__ import annotations

from enum import Enum

from gateway.cia import CW_FAULT_RESET


class State(Enum):
    """CiA 402 states with the statusword bits 0-6 each shows (bit 4 voltage enabled, bit 5 quick stop)."""

    NOT_READY_TO_SWITCH_ON = 0x0000
    SWITCH_ON_DISABLED = 0x0040
    READY_TO_SWITCH_ON = 0x0031
    SWITCHED_ON = 0x0033
    OPERATION_ENABLED = 0x0037
    QUICK_STOP_ACTIVE = 0x0017
    FAULT_REACTION_ACTIVE = 0x001F
    FAULT = 0x0008

    @property
    def label(self) -> str:
        """The state's name as CiA 402 (and canopen's BaseNode402) spells it."""
        return self.name.replace("_", " ")


_S = State
# (state, command) -> next state, with the CiA 402 transition numbers.
_TRANSITIONS = {
    **{(s, "disable_voltage"): _S.SWITCH_ON_DISABLED for s in _S},  # 7, 9, 10, 12
    (_S.SWITCH_ON_DISABLED, "shutdown"): _S.READY_TO_SWITCH_ON,  # 2
    (_S.READY_TO_SWITCH_ON, "quick_stop"): _S.SWITCH_ON_DISABLED,  # 7
    (_S.READY_TO_SWITCH_ON, "switch_on"): _S.SWITCHED_ON,  # 3
    (_S.READY_TO_SWITCH_ON, "enable_operation"): _S.OPERATION_ENABLED,  # 3 + 4
    (_S.SWITCHED_ON, "quick_stop"): _S.SWITCH_ON_DISABLED,  # 10
    (_S.SWITCHED_ON, "shutdown"): _S.READY_TO_SWITCH_ON,  # 6
    (_S.SWITCHED_ON, "enable_operation"): _S.OPERATION_ENABLED,  # 4
    (_S.OPERATION_ENABLED, "quick_stop"): _S.QUICK_STOP_ACTIVE,  # 11
    (_S.OPERATION_ENABLED, "shutdown"): _S.READY_TO_SWITCH_ON,  # 8
    (_S.OPERATION_ENABLED, "switch_on"): _S.SWITCHED_ON,  # 5
}


def _decode(cw: int) -> str:
    """The device-control command in controlword bits 0-3 (CiA 402 table 'device control commands')."""
    if not cw & 0x2:
        return "disable_voltage"
    if not cw & 0x4:
        return "quick_stop"
    if not cw & 0x1:
        return "shutdown"
    return "enable_operation" if cw & 0x8 else "switch_on"


class StateMachine:
    """CiA 402 device control. `quick_stop_option` is 0x605A (0..8).

    Quick stop option codes: 0 disable drive at once; 1, 2, 3, 4 stop then switch on disabled;
    5, 6, 7, 8 stop and stay in quick stop active (1/5 on the profile deceleration, the others on
    the quick stop deceleration; the motor model decides the ramp).
    """

    def __init__(self) -> None:
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.quick_stop_option = 6
        self._last_cw = 0

    def power_up(self) -> None:
        """Transition 0+1: self-test done, the drive waits in switch on disabled."""
        self.state = State.SWITCH_ON_DISABLED
        self._last_cw = 0

    def command(self, cw: int) -> State:
        """Apply one controlword; returns the new state. Fault reset acts on the rising edge of bit 7."""
        rising_reset = bool(cw & CW_FAULT_RESET) and not self._last_cw & CW_FAULT_RESET
        self._last_cw = cw
        s = self.state
        if s is State.FAULT:
            if rising_reset:
                self.state = State.SWITCH_ON_DISABLED  # transition 15
            return self.state
        if s in (State.FAULT_REACTION_ACTIVE, State.NOT_READY_TO_SWITCH_ON):
            return s  # only automatic transitions leave these
        if cw & CW_FAULT_RESET:
            return s  # fault reset outside FAULT: no device-control command
        cmd = _decode(cw)
        if s is State.OPERATION_ENABLED and cmd == "quick_stop" and self.quick_stop_option == 0:
            self.state = State.SWITCH_ON_DISABLED  # option 0: disable the drive at once
        elif s is State.QUICK_STOP_ACTIVE and cmd == "enable_operation":
            if self.quick_stop_option >= 5:
                self.state = State.OPERATION_ENABLED  # 16
        else:
            self.state = _TRANSITIONS.get((s, cmd), s)
        return self.state

    def fault(self) -> None:
        """A fault was detected: transition 13 to fault reaction active (from any state but FAULT)."""
        if self.state is not State.FAULT:
            self.state = State.FAULT_REACTION_ACTIVE

    def tick(self, stopped: bool) -> State:
        """Automatic transitions once the motion has stopped: 14 (fault) and the quick stop ending."""
        if stopped:
            if self.state is State.FAULT_REACTION_ACTIVE:
                self.state = State.FAULT  # 14
            elif self.state is State.QUICK_STOP_ACTIVE and self.quick_stop_option < 5:
                self.state = State.SWITCH_ON_DISABLED  # 12 (automatic for options 1..4)
        return self.state

    @property
    def enabled(self) -> bool:
        """The position loop follows the demand (operation enabled)."""
        return self.state is State.OPERATION_ENABLED

    @property
    def stopping(self) -> bool:
        """The drive brakes on a ramp (quick stop or fault reaction)."""
        return self.state in (State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE)
