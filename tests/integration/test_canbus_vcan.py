"""The gateway's lean SocketCAN bus (gateway.canbus) on a real vcan0 (inside UML)."""

from __future__ import annotations

import time

import can
import pytest

from gateway.canbus import open_bus
from gateway.config import load_config

pytestmark = pytest.mark.vcan


@pytest.fixture
def buses():
    cfg = load_config(overrides={"can": {"interface": "socketcan", "channel": "vcan0"}}).can
    lean, other = open_bus(cfg), can.Bus(interface="socketcan", channel="vcan0")
    yield lean, other
    lean.shutdown()
    other.shutdown()


def test_recv_0_returns_at_once_with_nothing_queued_then_each_frame_in_order(buses):
    lean, other = buses
    assert type(lean).__name__ == "LeanSocketcanBus"
    t0 = time.monotonic()
    assert lean.recv(0) is None and lean.recv(0.0) is None
    assert time.monotonic() - t0 < 0.05  # never waits
    for n in range(3):
        other.send(can.Message(arbitration_id=0x181 + n, data=[n, 2, 3], is_extended_id=False))
    time.sleep(0.05)
    got = [lean.recv(0) for _ in range(4)]
    assert [m.arbitration_id for m in got[:3]] == [0x181, 0x182, 0x183] and got[3] is None
    assert bytes(got[1].data) == b"\x01\x02\x03" and got[1].channel == "vcan0"
    assert abs(got[0].timestamp - time.time()) < 5  # the kernel's receive stamp, wall clock


def test_recv_with_a_timeout_waits_for_a_frame_and_sends_go_out(buses):
    lean, other = buses
    t0 = time.monotonic()
    assert lean.recv(0.2) is None
    assert time.monotonic() - t0 >= 0.15  # waited, as python-can's recv does
    lean.send(can.Message(arbitration_id=0x201, data=[7], is_extended_id=False))
    msg = other.recv(2.0)
    assert msg is not None and msg.arbitration_id == 0x201 and bytes(msg.data) == b"\x07"
    lean.set_filters([{"can_id": 0x300, "can_mask": 0x7FF}])  # filtered in the kernel
    other.send(can.Message(arbitration_id=0x201, data=[1], is_extended_id=False))
    other.send(can.Message(arbitration_id=0x300, data=[2], is_extended_id=False))
    msg = lean.recv(2.0)
    assert msg is not None and msg.arbitration_id == 0x300
