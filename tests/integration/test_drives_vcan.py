"""The simulated drives as a separate `cellgate drives` process on a real vcan0 (inside UML).

The master side is the python canopen library (Network, BaseNode402, SDO, PDO, NMT, SYNC), never
the project's own master; frames are checked from a candump -L capture where timing matters.
"""

from __future__ import annotations

import itertools
import statistics
import time

import canopen
import pytest

pytestmark = pytest.mark.vcan

NODES = (1, 2, 3, 4, 5)


def _heartbeats(frames, node):
    return [f for f in frames if f.can_id == 0x700 + node]


def test_bootup_heartbeat_period_and_nmt(candump, start_drives, master, vcan_config):
    drives = start_drives("--heartbeat-ms", "50")
    time.sleep(1.2)
    frames = candump.frames()
    for node in NODES:
        hb = _heartbeats(frames, node)
        assert hb and hb[0].data == b"\x00", f"node {node}: first frame is not the boot-up message"
        states = {f.data for f in hb[1:]}
        assert states == {b"\x7f"}, f"node {node}: heartbeat states {states}"
        period = statistics.median(b.t - a.t for a, b in itertools.pairwise(hb[1:]))
        assert period == pytest.approx(0.050, abs=0.010), f"node {node}: heartbeat period {period:.4f} s"

    def last_state(node, after):
        time.sleep(0.25)
        hb = [f for f in _heartbeats(candump.frames(), node) if f.t > after]
        return hb[-1].data[0]

    node = master.axes["X"]
    mark = candump.frames()[-1].t
    node.nmt.state = "OPERATIONAL"
    assert last_state(1, mark) == 0x05
    mark = candump.frames()[-1].t
    node.nmt.state = "STOPPED"
    assert last_state(1, mark) == 0x04
    with pytest.raises(canopen.SdoCommunicationError):
        node.sdo[0x1000].raw  # noqa: B018  (no SDO service in STOPPED)
    node.nmt.state = "PRE-OPERATIONAL"
    assert last_state(1, candump.frames()[-1].t) == 0x7F
    assert node.sdo[0x1000].raw == 0x00020192
    node.sdo[0x1017].raw = 80
    mark = candump.frames()[-1].t
    node.nmt.state = "RESET"  # reset node: boot-up again, dictionary back to defaults
    time.sleep(0.4)
    hb = [f for f in _heartbeats(candump.frames(), 1) if f.t > mark]
    assert hb[0].data == b"\x00" and hb[-1].data == b"\x7f"
    assert node.sdo[0x1017].raw == 50  # the configured value, not the one written before the reset
    mark = candump.frames()[-1].t
    node.nmt.state = "RESET COMMUNICATION"
    time.sleep(0.3)
    assert next(f.data for f in _heartbeats(candump.frames(), 1) if f.t > mark) == b"\x00"
    assert drives.stop() == 0  # clean exit on SIGTERM
