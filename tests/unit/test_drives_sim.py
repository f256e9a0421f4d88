"""The simulated drives in-process on python-can's virtual bus, against the python canopen master.

SYNC is sent by hand (`network.sync.transmit()`), so each test controls the drives' clock.
"""

from __future__ import annotations

import itertools
import math
import threading
import time

import can
import canopen
import pytest

from drives import DriveSet, State, eds_path
from drives.drive import STALE_SYNC_S
from gateway.config import load_config

_channels = itertools.count()
CYCLE_MS = 8.0


class Bus(can.Listener):
    """The test's side of the bus: a canopen master network plus a raw frame log."""

    def __init__(self, channel: str, cfg) -> None:
        super().__init__()
        self.frames: list[can.Message] = []
        self.lock = threading.Lock()
        self.net = canopen.Network(can.Bus(interface="virtual", channel=channel))
        self.net.NOTIFIER_CYCLE = 0.1
        self.net.listeners.append(self)
        self.net.connect()
        self.nodes = {}
        for name, axis in cfg.axes.items():
            node = canopen.RemoteNode(axis.node_id, str(eds_path(cfg)))
            self.net.add_node(node)
            self.nodes[name] = node

    # can.Listener protocol
    def on_message_received(self, msg: can.Message) -> None:
        with self.lock:
            self.frames.append(msg)

    def stop(self) -> None:
        pass

    def ids(self) -> list[int]:
        with self.lock:
            return [m.arbitration_id for m in self.frames]

    def clear(self) -> None:
        with self.lock:
            self.frames.clear()

    def sync(self, n: int = 1) -> None:
        for _ in range(n):
            self.net.sync.transmit()
            time.sleep(0.002)
        time.sleep(0.01)


@pytest.fixture
def cell():
    cfg = load_config(overrides={"cycle_ms": CYCLE_MS})
    channel = f"drives-test-{next(_channels)}"
    drives_bus = can.Bus(interface="virtual", channel=channel)
    master = Bus(channel, cfg)
    drives = DriveSet(cfg, drives_bus).start()
    time.sleep(0.05)
    yield cfg, drives, master
    drives.stop()
    drives_bus.shutdown()
    master.net.disconnect()


def _enable(master, node, drive):
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.01)
    for cw in (0x06, 0x07, 0x0F):
        node.sdo[0x6040].raw = cw
    assert drive.state is State.OPERATION_ENABLED


def test_boot_up_heartbeat_and_identity(cell):
    cfg, drives, master = cell
    master.clear()
    drives.stop()
    drives.start()
    time.sleep(0.25)
    frames = [(m.arbitration_id, bytes(m.data)) for m in master.frames]
    for axis in cfg.axes.items():
        nid = axis[1].node_id
        hb = [d for i, d in frames if i == 0x700 + nid]
        assert hb[0] == b"\x00" and set(hb[1:]) == {b"\x7f"}
        node = master.nodes[axis[0]]
        assert node.sdo[0x1018][4].raw == nid and node.sdo[0x1000].raw == 0x00020192
        assert node.sdo[0x607D][2].raw == round(axis[1].max * axis[1].counts_per_unit)
        assert node.sdo[0x6065].raw == round(axis[1].following_error_window * axis[1].counts_per_unit)


def test_tpdos_go_out_on_sync_only_in_operational_and_per_transmission_type(cell):
    master = cell[2]
    node = master.nodes["X"]
    master.clear()
    master.sync(3)
    assert 0x181 not in master.ids()  # pre-operational: no PDOs
    node.nmt.state = "OPERATIONAL"
    master.clear()
    master.sync(4)
    assert master.ids().count(0x181) == 4
    node.nmt.state = "PRE-OPERATIONAL"
    node.sdo[0x1800][2].raw = 2  # every second SYNC
    node.nmt.state = "OPERATIONAL"
    master.clear()
    master.sync(6)
    assert master.ids().count(0x181) == 3
    node.nmt.state = "STOPPED"
    master.clear()
    master.sync(2)
    assert 0x181 not in master.ids()
    with pytest.raises(canopen.SdoCommunicationError):
        node.sdo.RESPONSE_TIMEOUT = 0.1
        node.sdo[0x1000].raw  # noqa: B018


def test_a_starved_drive_skips_the_tpdos_of_stale_syncs_and_answers_fresh_ones(cell):
    master = cell[2]
    drive = cell[1]["X"]
    master.nodes["X"].nmt.state = "OPERATIONAL"
    syncs = drive.sync_count
    with drive.lock:  # the drive gets no CPU while five SYNCs queue up
        master.clear()
        for _ in range(5):
            master.net.sync.transmit()
        time.sleep(STALE_SYNC_S + 0.02)
    time.sleep(0.02)
    assert 0x181 not in master.ids() and drive.stale_syncs == 5  # counted, not answered late
    master.sync()
    assert master.ids().count(0x181) == 1 and drive.sync_count == syncs + 6


def test_a_sync_handled_after_its_synchronous_window_gets_no_tpdo(cell):
    """0x1007 (us): a SYNC the drive gets to later than the window after the bus received it is
    counted and its motion done, but not answered; one in time is; 0 means no window."""
    master = cell[2]
    node, drive = master.nodes["X"], cell[1]["X"]
    node.sdo[0x1007].raw = 20_000  # 20 ms
    node.nmt.state = "OPERATIONAL"
    syncs = drive.sync_count
    master.clear()
    with drive.lock:  # handled 40 ms late
        master.net.sync.transmit()
        time.sleep(0.04)
    time.sleep(0.02)
    assert 0x181 not in master.ids() and drive.window_syncs == 1 and drive.stale_syncs == 0
    master.sync()
    assert master.ids().count(0x181) == 1 and drive.sync_count == syncs + 2
    node.sdo[0x1007].raw = 0
    master.clear()
    with drive.lock:
        master.net.sync.transmit()
        time.sleep(0.04)
    time.sleep(0.02)
    assert master.ids().count(0x181) == 1 and drive.window_syncs == 1


def test_synchronous_rpdo_acts_at_the_next_sync(cell):
    _, drives, master = cell
    node, drive = master.nodes["Y"], drives["Y"]
    node.nmt.state = "OPERATIONAL"
    node.rpdo.read()
    node.rpdo[1]["Controlword"].raw = 0x06
    node.rpdo[1]["Target position"].raw = 0
    node.rpdo[1].transmit()
    time.sleep(0.02)
    assert drive.state is State.SWITCH_ON_DISABLED  # received, not yet applied
    master.sync()
    assert drive.state is State.READY_TO_SWITCH_ON
    node.rpdo[2]["Controlword"].raw = 0x07  # RPDO2 is event-driven (255): acts on reception
    node.rpdo[2]["Modes of operation"].raw = 8
    node.rpdo[2].transmit()
    time.sleep(0.02)
    assert drive.state is State.SWITCHED_ON


def test_remap_over_sdo_is_reread_and_bad_mappings_are_refused(cell):
    _, drives, master = cell
    node, drive = master.nodes["B1"], drives["B1"]
    node.tpdo.read()
    tpdo = node.tpdo[1]
    tpdo.clear()
    tpdo.add_variable(0x6064)  # position only: 4 bytes
    tpdo.save()
    node.nmt.state = "OPERATIONAL"
    master.clear()
    master.sync()
    frames = [m for m in master.frames if m.arbitration_id == 0x183]
    assert frames and len(frames[-1].data) == 4
    node.nmt.state = "PRE-OPERATIONAL"
    with pytest.raises(canopen.SdoAbortedError):
        node.sdo[0x1A01][1].raw = 0x10000020  # device type is not mappable
        node.sdo[0x1A01][0].raw = 1
    with pytest.raises(canopen.SdoAbortedError):
        for sub in range(1, 4):
            node.sdo[0x1A02][sub].raw = 0x60640020
        node.sdo[0x1A02][0].raw = 3  # 96 bits > 64
    assert drive.snapshot()["state"] == "SWITCH ON DISABLED"


def _sync_and_wait(master, drive, timeout: float = 2.0) -> None:
    """One SYNC, then wait until the drive has run its cycle (not a fixed sleep: the machine may stall)."""
    count = drive.sync_count
    master.net.sync.transmit()
    deadline = time.monotonic() + timeout
    while drive.sync_count == count:
        assert time.monotonic() < deadline, "the drive did not process the SYNC"
        time.sleep(0.0005)
    with drive.lock:  # held through the whole SYNC handling: the cycle is complete
        pass


def test_csp_following_and_quantized_settling(cell):
    _, drives, master = cell
    node, drive = master.nodes["X"], drives["X"]
    _enable(master, node, drive)
    node.rpdo.read()
    node.rpdo[1]["Controlword"].raw = 0x0F
    cfg = drives.cfg
    a = math.exp(-CYCLE_MS / 1000 / cfg.drives.following_lag_s)
    speed, accel = 100_000.0, 300_000.0  # counts/s, counts/s^2: within X's limits
    velocity = position = 0.0
    lags = []
    for _ in range(150):
        velocity = min(speed, velocity + accel * CYCLE_MS / 1000)
        position += velocity * CYCLE_MS / 1000
        node.rpdo[1]["Target position"].raw = round(position)
        node.rpdo[1].transmit()
        _sync_and_wait(master, drive)
        lags.append(drive.following_error)
    expected = speed * CYCLE_MS / 1000 * a / (1 - a)
    assert max(abs(fe - expected) for fe in lags[100:]) <= 3
    final = round(position)
    for _ in range(60):
        node.rpdo[1].transmit()
        master.net.sync.transmit()
        time.sleep(0.002)
    time.sleep(0.02)
    assert drive.position == final and drive.following_error == 0
    assert node.sdo[0x6041].raw & 0x0400  # target reached


@pytest.mark.parametrize(
    ("setup", "target", "code"),
    [
        (lambda n: n.sdo[0x607D][2].__setattr__("raw", 1000), 1500, 0x8612),  # software limit
        (lambda n: None, 10**6, 0x8400),  # a step the axis cannot make in one cycle
        (lambda n: n.sdo[0x6065].__setattr__("raw", 10), 5000, 0x8611),  # following error
    ],
)
def test_faults_raise_emcy_error_code_and_fault_state(cell, setup, target, code):
    _, drives, master = cell
    node, drive = master.nodes["B2"], drives["B2"]
    setup(node)
    _enable(master, node, drive)
    node.rpdo.read()
    node.rpdo[1]["Controlword"].raw = 0x0F
    node.rpdo[1]["Target position"].raw = target
    for _ in range(10):
        node.rpdo[1].transmit()
        master.net.sync.transmit()
        time.sleep(0.003)
    time.sleep(0.02)
    assert drive.state is State.FAULT
    assert node.sdo[0x603F].raw == code and node.sdo[0x1003][1].raw == code
    assert node.emcy.log and node.emcy.log[-1].code == code
    if code == 0x8612:
        assert abs(drive.position) <= 1  # refused: never moved toward it
    node.sdo[0x6040].raw = 0x00
    node.sdo[0x6040].raw = 0x80  # fault reset (rising edge)
    assert drive.state is State.SWITCH_ON_DISABLED and node.sdo[0x603F].raw == 0
    time.sleep(0.01)
    assert node.emcy.log[-1].code == 0  # error reset EMCY


def test_loss_of_sync_faults_in_csp_when_enabled(cell):
    cfg, drives, master = cell
    node, drive = master.nodes["C"], drives["C"]
    _enable(master, node, drive)
    time.sleep(cfg.drives.sync_loss_periods * CYCLE_MS / 1000 * 0.5)
    assert drive.state is State.OPERATION_ENABLED
    time.sleep(cfg.drives.sync_loss_periods * CYCLE_MS / 1000 + 0.05)
    assert drive.state is State.FAULT and drive.error_code == 0x8700


def test_drives_clock_wakes_mid_cycle_while_syncs_come(cell, monkeypatch):
    """The watchdogs run half a SYNC period after a SYNC, never with one (a master's SYNC shares the CPUs)."""
    _cfg, drives, master = cell
    drive = drives["X"]
    polls: list[float] = []
    poll = drive.poll
    monkeypatch.setattr(drive, "poll", lambda now: (polls.append(time.monotonic()), poll(now)))
    period = drive.sync_period
    syncs: list[float] = []
    next_sync = time.monotonic()
    while len(syncs) < 40:  # SYNCs at the drive's period, on absolute deadlines
        next_sync += period
        time.sleep(max(0.0, next_sync - time.monotonic()))
        master.net.sync.transmit()
        syncs.append(time.monotonic())
    phases = sorted((t - max(s for s in syncs if s < t)) / period for t in polls if syncs[5] < t < syncs[-1])
    assert len(phases) >= 5
    # a loaded machine delays a wake-up now and then; a clock that ignored the SYNCs would spread
    # its phases evenly over the period
    assert sum(0.3 < p < 0.8 for p in phases) >= 0.75 * len(phases), phases


def test_profile_position_mode(cell):
    _, drives, master = cell
    node, drive = master.nodes["X"], drives["X"]
    node.sdo[0x6060].raw = 1
    _enable(master, node, drive)
    node.sdo[0x607A].raw = 20000
    node.sdo[0x6040].raw = 0x1F
    node.sdo[0x6040].raw = 0x0F
    for _ in range(200):
        master.net.sync.transmit()
        time.sleep(0.002)
        if drive.target_reached and drive.position == 20000:
            break
    assert drive.position == 20000 and node.sdo[0x6041].raw & 0x0400
    with pytest.raises(canopen.SdoAbortedError):
        node.sdo[0x6060].raw = 9  # CSV is not supported


def test_nmt_reset_restores_defaults_and_reboots(cell):
    cfg, _, master = cell
    node = master.nodes["Y"]
    node.sdo[0x6065].raw = 7
    node.sdo[0x1017].raw = 0
    master.clear()
    node.nmt.state = "RESET"
    time.sleep(0.2)
    assert node.sdo[0x6065].raw == round(cfg.axes["Y"].following_error_window * cfg.axes["Y"].counts_per_unit)
    hb = [bytes(m.data) for m in master.frames if m.arbitration_id == 0x702]
    assert hb[0] == b"\x00" and hb[-1] == b"\x7f"


def test_runtime_control_silence_drop_delay_and_errors(cell):
    _, drives, master = cell
    node = master.nodes["B1"]
    node.nmt.state = "OPERATIONAL"
    assert drives.control("silence B1 on") == "ok silence B1 on"
    master.clear()
    time.sleep(0.25)
    master.sync(2)
    assert 0x703 not in master.ids() and 0x183 not in master.ids()
    assert node.sdo[0x2000][1].raw == 1  # the same switch over SDO
    node.sdo[0x2000][1].raw = 0
    node.sdo[0x2000][3].raw = 2  # drop the next two TPDOs
    master.clear()
    master.sync(3)
    assert master.ids().count(0x183) == 1
    assert drives.control("delay 3 40").startswith("ok")
    master.clear()
    master.net.sync.transmit()
    time.sleep(0.02)
    assert 0x183 not in master.ids()
    time.sleep(0.05)
    assert 0x183 in master.ids()
    assert drives.control("fault 3 0x5000").startswith("ok") and drives["B1"].state is State.FAULT
    for bad, why in [
        ("fault 9 0x5000", "no drive with node id 9"),
        ("silence 1 maybe", "on or off"),
        ("drop 1 -3", "drop takes"),
        ("warp 1 2", "unknown command"),
        ("fault Z 1", "unknown axis"),
        ("delay 1 x", "invalid literal"),
    ]:
        reply = drives.control(bad)
        assert reply.startswith("error:") and why in reply and "\n" not in reply


def test_eds_has_the_required_objects_and_mappable_process_data():
    import canopen as co

    od = co.import_od(str(eds_path(load_config())), 1)
    for index in (0x1000, 0x1001, 0x1003, 0x1016, 0x1017, 0x1018, 0x603F, 0x6040, 0x6041, 0x605A, 0x6060):
        assert index in od
    for index in (0x6061, 0x6064, 0x606C, 0x6065, 0x6066, 0x607A, 0x607D, 0x6081, 0x6083, 0x60F4, 0x6502):
        assert index in od
    for n in range(4):
        assert {0x1400 + n, 0x1600 + n, 0x1800 + n, 0x1A00 + n} <= set(od)
    for index in (0x6040, 0x6041, 0x6064, 0x607A, 0x60F4, 0x606C, 0x6060, 0x6061):
        assert od[index].pdo_mappable
    assert not od[0x1000].pdo_mappable
    assert od[0x1400][1].default == 0x201 and od[0x1800][1].default == 0x181
    assert od[0x1800][2].default == 1 and od[0x1600][0].default == 2
