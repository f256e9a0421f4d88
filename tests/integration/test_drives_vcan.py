"""The simulated drives as a separate `cellgate drives` process on a real vcan0 (inside UML).

The master side is the python canopen library (Network, BaseNode402, SDO, PDO, NMT, SYNC), never
the project's own master; frames are checked from a candump -L capture where timing matters.
"""

from __future__ import annotations

import itertools
import math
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
    frames = candump.frames(through=time.time())
    for node in NODES:
        hb = _heartbeats(frames, node)
        assert hb and hb[0].data == b"\x00", f"node {node}: first frame is not the boot-up message"
        states = {f.data for f in hb[1:]}
        assert states == {b"\x7f"}, f"node {node}: heartbeat states {states}"
        period = statistics.median(b.t - a.t for a, b in itertools.pairwise(hb[1:]))
        assert period == pytest.approx(0.050, abs=0.010), f"node {node}: heartbeat period {period:.4f} s"

    def last_state(node, after):
        time.sleep(0.25)
        hb = [f for f in _heartbeats(candump.frames(through=time.time()), node) if f.t > after]
        return hb[-1].data[0]

    node = master.axes["X"]
    mark = time.time()
    node.nmt.state = "OPERATIONAL"
    assert last_state(1, mark) == 0x05
    mark = time.time()
    node.nmt.state = "STOPPED"
    assert last_state(1, mark) == 0x04
    with pytest.raises(canopen.SdoCommunicationError):
        node.sdo[0x1000].raw  # noqa: B018  (no SDO service in STOPPED)
    node.nmt.state = "PRE-OPERATIONAL"
    assert last_state(1, time.time()) == 0x7F
    assert node.sdo[0x1000].raw == 0x00020192
    node.sdo[0x1017].raw = 80
    mark = time.time()
    node.nmt.state = "RESET"  # reset node: boot-up again, dictionary back to defaults
    time.sleep(0.4)
    hb = [f.data for f in _heartbeats(candump.frames(through=time.time()), 1) if f.t > mark]
    assert b"\x00" in hb and set(hb[hb.index(b"\x00") + 1 :]) == {b"\x7f"}  # boot-up, then pre-op
    assert node.sdo[0x1017].raw == 50  # the configured value, not the one written before the reset
    mark = time.time()
    node.nmt.state = "RESET COMMUNICATION"
    time.sleep(0.3)
    assert b"\x00" in [f.data for f in _heartbeats(candump.frames(through=time.time()), 1) if f.t > mark]
    assert drives.stop() == 0  # clean exit on SIGTERM


CYCLE_S = 0.008


def _start_cyclic(master, names=None):
    """SYNC and every selected axis's RPDO1 (controlword + target) at the 8 ms cycle, NMT operational."""
    nodes = [master.axes[n] for n in (names or master.axes)]
    for node in nodes:
        node.nmt.wait_for_heartbeat(2.0)  # the master learns the NMT state (PDO setup needs it)
        node.setup_402_state_machine()
        node.rpdo[1]["Target position"].raw = node.sdo[0x6064].raw
        node.rpdo[1]["Controlword"].raw = 0
        node.rpdo[1].start(CYCLE_S)
    master.sync.start(CYCLE_S)
    for node in nodes:
        node.nmt.state = "OPERATIONAL"
    time.sleep(0.1)
    return nodes


def _emcys(frames, node):
    return [
        int.from_bytes(f.data[:2], "little") for f in frames if f.can_id == 0x80 + node and len(f.data) == 8
    ]


def test_basenode402_enable_quick_stop_and_fault_reset(candump, drives_process, master):
    nodes = _start_cyclic(master)
    for node in nodes:
        node.state = "OPERATION ENABLED"
        assert node.statusword & 0x6F == 0x27 and node.statusword & 0x1000  # CSP: target followed
        node.state = "SWITCH ON DISABLED"
        node.state = "OPERATION ENABLED"
        node.state = "QUICK STOP ACTIVE"
        node.check_statusword()
        assert node.statusword & 0x6F == 0x07  # quick stop bit 5 clear
        node.state = "SWITCH ON DISABLED"
        node.state = "OPERATION ENABLED"
        assert drives_process.control(f"fault {node.id} 0x5000").startswith("ok")
        deadline = time.monotonic() + 1.0
        while not node.is_faulted() and time.monotonic() < deadline:
            node.check_statusword()
        assert node.state == "FAULT" and node.sdo[0x603F].raw == 0x5000
        node.reset_from_fault()
        assert node.state == "OPERATION ENABLED" and node.sdo[0x603F].raw == 0
        node.state = "SWITCH ON DISABLED"
    for node in nodes:  # the master's EMCY consumer saw the fault, then the error reset
        assert [e.code for e in node.emcy.log][-2:] == [0x5000, 0x0000]


def test_csp_follows_moving_target_within_lag(drives_process, master, vcan_config):
    node = master.axes["X"]
    node.nmt.wait_for_heartbeat(2.0)
    node.tpdo.read()
    node.tpdo[2].enabled = True  # mode display, following error actual 0x60F4, error code
    node.tpdo[2].save()
    _start_cyclic(master, ["X"])
    node.state = "OPERATION ENABLED"
    master.sync.stop()  # from here the test is a CSP master: one target, then SYNC, every cycle
    node.rpdo[1].stop()
    axis = vcan_config.axes["X"]
    speed = 0.25 * axis.vmax * axis.counts_per_unit  # counts/s
    # The first-order loop (time constant lag_s), advanced one cycle per SYNC, trails a ramp by:
    a = math.exp(-CYCLE_S / vcan_config.drives.following_lag_s)
    expected = speed * CYCLE_S * a / (1 - a)
    start = node.sdo[0x6064].raw
    samples = []
    node.tpdo[2].add_callback(lambda pdo: samples.append(pdo[1].raw))
    accel, velocity, position = 0.25 * axis.amax * axis.counts_per_unit, 0.0, 0.0
    for _ in range(200):  # a ramp that accelerates within the axis's limits, then cruises
        velocity = min(speed, velocity + accel * CYCLE_S)
        position += velocity * CYCLE_S
        target = start + round(position)
        node.rpdo[1]["Target position"].raw = target
        node.rpdo[1].transmit()
        master.sync.transmit()
        time.sleep(CYCLE_S)
    lags = samples[130:]  # cruising, transient settled
    assert len(lags) > 50
    assert max(abs(fe - expected) for fe in lags) <= 2, (
        f"following error {lags[-5:]} vs {expected:.1f} counts"
    )
    held = 0
    while held < 40:  # brake within the limits, then hold: the axis settles on its exact count
        held += velocity == 0
        velocity = max(0.0, velocity - accel * CYCLE_S)
        position += velocity * CYCLE_S
        target = start + round(position)
        node.rpdo[1]["Target position"].raw = target
        node.rpdo[1].transmit()
        master.sync.transmit()
        time.sleep(CYCLE_S)
    assert (node.tpdo[1]["Position actual value"].raw, samples[-1]) == (target, 0)
    node.rpdo[1]["Controlword"].raw = 0x00  # disable before SYNC stops (else: loss of SYNC)
    node.rpdo[1].transmit()
    master.sync.transmit()
    time.sleep(0.05)
    assert node.sdo[0x6041].raw & 0x4F == 0x40
    assert node.sdo[0x6064].raw == target and node.sdo[0x606C].raw == 0


def test_following_error_raises_emcy_8611_and_fault(candump, drives_process, master, vcan_config):
    (node,) = _start_cyclic(master, ["Y"])
    node.sdo[0x6065].raw = 200  # counts: far below the lag at this speed
    node.state = "OPERATION ENABLED"
    axis = vcan_config.axes["Y"]
    speed = 0.5 * axis.vmax * axis.counts_per_unit
    t0 = time.monotonic()
    while not node.is_faulted() and time.monotonic() - t0 < 2.0:
        node.rpdo[1]["Target position"].raw = round(speed * (time.monotonic() - t0))
        time.sleep(CYCLE_S / 2)
        node.check_statusword()
    assert node.state == "FAULT"
    assert node.sdo[0x603F].raw == 0x8611 and node.sdo[0x1003][1].raw == 0x8611
    assert node.sdo[0x1001].raw & 0x01
    assert 0x8611 in _emcys(candump.frames(through=time.time()), node.id)


def test_software_limit_target_is_refused_with_fault(candump, drives_process, master):
    (node,) = _start_cyclic(master, ["B1"])
    start = node.sdo[0x6064].raw
    node.sdo[0x607D][2].raw = start + 1000
    node.state = "OPERATION ENABLED"
    node.rpdo[1]["Target position"].raw = start + 1500
    time.sleep(0.3)
    node.check_statusword()
    assert node.state == "FAULT" and node.sdo[0x603F].raw == 0x8612
    assert 0x8612 in _emcys(candump.frames(through=time.time()), node.id)
    assert abs(node.sdo[0x6064].raw - start) <= 1  # it never moved toward the refused target


def test_target_step_beyond_axis_speed_faults(drives_process, master):
    (node,) = _start_cyclic(master, ["C"])
    node.state = "OPERATION ENABLED"
    vmax = node.sdo[0x607F].raw
    node.rpdo[1]["Target position"].raw = node.sdo[0x6064].raw + round(3 * vmax * CYCLE_S)
    time.sleep(0.2)
    node.check_statusword()
    assert node.state == "FAULT" and node.sdo[0x603F].raw == 0x8400


def test_loss_of_sync_faults_after_configured_periods(candump, drives_process, master, vcan_config):
    (node,) = _start_cyclic(master, ["B2"])
    node.state = "OPERATION ENABLED"
    master.sync.stop()
    stopped = time.time()  # the clock of candump's stamps
    time.sleep(vcan_config.drives.sync_loss_periods * CYCLE_S + 0.3)
    assert node.sdo[0x603F].raw == 0x8700
    assert node.sdo[0x6041].raw & 0x4F == 0x08
    emcy = [f for f in candump.frames(through=time.time()) if f.can_id == 0x84 and f.data[:2] == b"\x00\x87"]
    assert emcy and emcy[0].t - stopped >= vcan_config.drives.sync_loss_periods * CYCLE_S * 0.8


def test_profile_position_mode_reaches_target(drives_process, master):
    node = master.axes["X"]
    node.sdo[0x6060].raw = 1
    assert node.sdo[0x6061].raw == 1
    master.sync.start(CYCLE_S)  # the drives' interpolation runs on the SYNC clock
    for cw in (0x06, 0x07, 0x0F):
        node.sdo[0x6040].raw = cw
    node.sdo[0x607A].raw = 40000
    node.sdo[0x6040].raw = 0x1F  # new set-point
    assert node.sdo[0x6041].raw & 0x1000  # set-point acknowledged
    node.sdo[0x6040].raw = 0x0F
    deadline = time.monotonic() + 3.0
    while not node.sdo[0x6041].raw & 0x0400 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert node.sdo[0x6041].raw & 0x0400 and node.sdo[0x6064].raw == 40000


def _od_variables(od):
    for obj in od.values():
        if isinstance(obj, canopen.objectdictionary.ODVariable):
            yield obj
        else:
            yield from obj.values()


def test_sdo_upload_and_download_of_every_object(drives_process, master):
    node = master.axes["X"]
    counts = {"read": 0, "written": 0, "refused": 0}
    for var in _od_variables(node.object_dictionary):
        raw = node.sdo.upload(var.index, var.subindex)
        counts["read"] += 1
        if var.data_type in canopen.objectdictionary.NUMBER_TYPES:
            assert len(raw) * 8 == len(var), f"0x{var.index:04X}:{var.subindex} size"
        if var.writable:
            node.sdo.download(var.index, var.subindex, raw)
            assert node.sdo.upload(var.index, var.subindex) == raw or var.index in (0x6041,)
            counts["written"] += 1
        else:
            with pytest.raises(canopen.SdoAbortedError):
                node.sdo.download(var.index, var.subindex, raw)
            counts["refused"] += 1
    assert counts["read"] == sum(1 for _ in _od_variables(node.object_dictionary))
    for index, sub in ((0x6065, 0), (0x6066, 0), (0x607D, 1), (0x6081, 0), (0x6085, 0), (0x2000, 2)):
        var = node.sdo[index] if sub == 0 else node.sdo[index][sub]
        old = var.raw
        var.raw = old + 1
        assert var.raw == old + 1
        var.raw = old
    with pytest.raises(canopen.SdoAbortedError):
        node.sdo[0x6060].raw = 3  # profile velocity is not supported (0x6502)


def test_rpdo_remap_over_sdo_takes_effect(drives_process, master):
    node = master.axes["B1"]
    node.rpdo.read()
    rpdo = node.rpdo[3]
    rpdo.clear()
    rpdo.add_variable(0x6081)
    rpdo.add_variable(0x6065)
    rpdo.cob_id = 0x400 + node.id
    rpdo.trans_type = 255
    rpdo.enabled = True
    rpdo.save()
    rpdo["Profile velocity"].raw = 123456
    rpdo["Following error window"].raw = 4321
    rpdo.transmit()
    time.sleep(0.1)
    assert node.sdo[0x6081].raw != 123456  # pre-operational: PDOs are not processed
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.1)
    rpdo.transmit()
    time.sleep(0.1)
    assert node.sdo[0x6081].raw == 123456 and node.sdo[0x6065].raw == 4321
    with pytest.raises(canopen.SdoAbortedError):  # a non-mappable object is refused
        node.sdo[0x1603][1].raw = 0x10170010
        node.sdo[0x1603][0].raw = 1


def test_fault_injection_silence_drop_and_delay(candump, start_drives, master):
    drives = start_drives("--silence", "5", "--drop-tpdo", "3:all")
    _start_cyclic(master, ["X", "Y", "B1", "B2"])
    assert drives.control("delay 4 30").startswith("ok")
    time.sleep(0.5)
    assert drives.control("silence 2 on").startswith("ok")
    time.sleep(0.5)
    frames = candump.frames(through=time.time())
    ids = {f.can_id for f in frames}
    assert 0x705 not in ids and 0x185 not in ids  # silenced from the start: no boot-up, nothing
    assert 0x183 not in ids and 0x703 in ids  # TPDOs dropped, heartbeat alive
    last2 = max(f.t for f in frames if f.can_id in (0x702, 0x182))
    tail = [f for f in frames if f.t > last2]
    assert tail and last2 < tail[-1].t - 0.3  # node 2 went quiet while the bus kept going
    assert drives.control("silence 2 off").startswith("ok")
    assert drives.control("bogus 1 2").startswith("error:")
    master.sync.stop()  # then every delayed TPDO is out
    time.sleep(0.3)
    frames = candump.frames(through=time.time())  # the heartbeats go on
    t1, t4 = ([f.t for f in frames if f.can_id == cob] for cob in (0x181, 0x184))
    # node 1 went operational a few SYNCs earlier: pair the last ten, sent in the same SYNCs
    assert all(b - a >= 0.025 for a, b in zip(t1[-10:], t4[-10:]))


def test_candump_shows_every_service_cob_id(candump, start_drives, master):
    drives = start_drives()
    nodes = _start_cyclic(master)
    for node in nodes:
        node.state = "OPERATION ENABLED"
        drives.control(f"fault {node.id} 0x5000")
    # the cyclic traffic has been logged many times over: stopped, it no longer keeps the CPU
    # from candump (below the drives and the master), which then catches up
    master.sync.stop()
    for node in nodes:
        node.rpdo[1].stop()
    services = (0x180, 0x200, 0x580, 0x600, 0x700, 0x080)
    ids = candump.cob_ids(expect={0x000, 0x080} | {base + n for n in NODES for base in services})
    for n in NODES:
        for base in services:
            assert base + n in ids, f"COB-ID 0x{base + n:03X} missing from the candump log"
    assert 0x080 in ids and 0x000 in ids
