"""The CiA 402 state machine alone: transitions, statusword bits, fault reset on the rising edge."""

from __future__ import annotations

import pytest
from canopen.profiles.p402 import State402
from hypothesis import given
from hypothesis import strategies as st

from drives.cia402 import State, StateMachine

SHUTDOWN, SWITCH_ON, ENABLE, DISABLE_VOLTAGE, QUICK_STOP, RESET = 0x06, 0x07, 0x0F, 0x00, 0x02, 0x80


def _machine(*cws: int, option: int = 6) -> StateMachine:
    sm = StateMachine()
    sm.quick_stop_option = option
    sm.power_up()
    for cw in cws:
        sm.command(cw)
    return sm


@pytest.mark.parametrize("state", list(State))
def test_statusword_bits_decode_to_the_same_state_in_basenode402(state):
    matches = [name for name, (mask, bits) in State402.SW_MASK.items() if state.value & mask == bits]
    assert matches[0] == state.label  # canopen checks the masks in this order


@pytest.mark.parametrize(
    ("cws", "expected"),
    [
        ((), State.SWITCH_ON_DISABLED),
        ((SHUTDOWN,), State.READY_TO_SWITCH_ON),
        ((SHUTDOWN, SWITCH_ON), State.SWITCHED_ON),
        ((SHUTDOWN, SWITCH_ON, ENABLE), State.OPERATION_ENABLED),
        ((SHUTDOWN, ENABLE), State.OPERATION_ENABLED),  # 3 + 4 in one command
        ((ENABLE,), State.SWITCH_ON_DISABLED),  # no shortcut from switch on disabled
        ((SHUTDOWN, SWITCH_ON, ENABLE, SWITCH_ON), State.SWITCHED_ON),  # 5
        ((SHUTDOWN, SWITCH_ON, ENABLE, SHUTDOWN), State.READY_TO_SWITCH_ON),  # 8
        ((SHUTDOWN, SWITCH_ON, ENABLE, DISABLE_VOLTAGE), State.SWITCH_ON_DISABLED),  # 9
        ((SHUTDOWN, SWITCH_ON, ENABLE, QUICK_STOP), State.QUICK_STOP_ACTIVE),  # 11
        ((SHUTDOWN, SWITCH_ON, ENABLE, QUICK_STOP, ENABLE), State.OPERATION_ENABLED),  # 16 (option 6)
        ((SHUTDOWN, SWITCH_ON, ENABLE, QUICK_STOP, DISABLE_VOLTAGE), State.SWITCH_ON_DISABLED),  # 12
        ((SHUTDOWN, SWITCH_ON, QUICK_STOP), State.SWITCH_ON_DISABLED),  # 10
        ((SHUTDOWN, QUICK_STOP), State.SWITCH_ON_DISABLED),  # 7
    ],
)
def test_device_control_transitions(cws, expected):
    assert _machine(*cws).state is expected


def test_quick_stop_options():
    assert _machine(SHUTDOWN, ENABLE, QUICK_STOP, option=0).state is State.SWITCH_ON_DISABLED
    sm = _machine(SHUTDOWN, ENABLE, QUICK_STOP, option=2)
    assert sm.state is State.QUICK_STOP_ACTIVE and sm.stopping
    sm.command(ENABLE)
    assert sm.state is State.QUICK_STOP_ACTIVE  # no transition 16 for options 0..4
    assert sm.tick(stopped=False) is State.QUICK_STOP_ACTIVE
    assert sm.tick(stopped=True) is State.SWITCH_ON_DISABLED  # ramp done: automatic
    sm6 = _machine(SHUTDOWN, ENABLE, QUICK_STOP, option=6)
    assert sm6.tick(stopped=True) is State.QUICK_STOP_ACTIVE  # options 5..8 stay


def test_fault_reaction_then_fault_reset_on_rising_edge_only():
    sm = _machine(SHUTDOWN, ENABLE)
    sm.fault()
    assert sm.state is State.FAULT_REACTION_ACTIVE and sm.stopping and not sm.enabled
    assert sm.command(ENABLE) is State.FAULT_REACTION_ACTIVE  # commands ignored while braking
    assert sm.tick(stopped=True) is State.FAULT
    sm.command(RESET)  # rising edge of bit 7
    assert sm.state is State.SWITCH_ON_DISABLED
    sm.fault()
    sm.tick(stopped=True)
    sm.command(RESET)  # bit 7 was already high: no edge
    assert sm.state is State.FAULT
    sm.command(DISABLE_VOLTAGE)
    sm.command(RESET)
    assert sm.state is State.SWITCH_ON_DISABLED
    held = _machine(SHUTDOWN, ENABLE)
    held.command(RESET | ENABLE)  # bit 7 high outside FAULT
    held.fault()
    held.tick(stopped=True)
    held.command(RESET | ENABLE)  # still high: no edge, stays in FAULT
    assert held.state is State.FAULT
    held.command(DISABLE_VOLTAGE)
    held.command(RESET)
    assert held.state is State.SWITCH_ON_DISABLED


@given(
    st.lists(st.sampled_from([0x00, 0x02, 0x06, 0x07, 0x0F, 0x80, 0x8F, 0x0B, 0x1F]), max_size=30), st.data()
)
def test_any_command_sequence_keeps_a_valid_state(cws, data):
    sm = _machine(option=data.draw(st.integers(0, 8)))
    for cw in cws:
        before = sm.state
        prev_bit7 = sm._last_cw & 0x80
        after = sm.command(cw)
        if data.draw(st.booleans()):
            sm.fault()
            sm.tick(stopped=True)
            assert sm.state is State.FAULT
        if before is State.FAULT:
            assert after in (State.FAULT, State.SWITCH_ON_DISABLED)
            assert (after is State.SWITCH_ON_DISABLED) == bool(cw & 0x80 and not prev_bit7)
        if after is State.OPERATION_ENABLED and before is not State.OPERATION_ENABLED:
            assert before in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.QUICK_STOP_ACTIVE)
        assert sm.enabled == (sm.state is State.OPERATION_ENABLED)
