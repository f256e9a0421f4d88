"""The CANopen master: boot, SDO configuration, PDO setup, NMT, CiA 402 sequencing, heartbeat, EMCY.

Lifecycle (like a ros2_control hardware interface):

- `open()`: connect the bus, one `canopen.BaseNode402` per axis from the drive EDS.
- `boot()`: NMT reset communication, then wait for every node's boot-up or heartbeat; the timeout
  names the missing nodes.
- `configure()`: in pre-operational, over SDO: mode 8 (CSP), the PDO layout, heartbeat producer
  (0x1017) and consumer of the gateway's heartbeat (0x1016), following-error window (0x6065),
  software limits (0x607D) from the config, and the synchronous window (0x1007).
- `start()`: NMT start, waiting until each node's heartbeat reports OPERATIONAL.
- `enable(axes)` / `disable()`: the CiA 402 sequence, one transition at a time, each with its own
  timeout. It runs in a command thread while the real-time loop streams SYNC and RPDOs: the
  controlword goes out in the cyclic RPDO, the statusword comes back in the cyclic TPDO.
- Per cycle, in the loop's thread: `write_targets(counts)`, `read()` shortly before the SYNC, then
  `sync()`. With a counted layout (gateway.master.layout) each SYNC carries its counter and each
  target RPDO the counter of the SYNC after the newest one the master has seen. While the loop
  runs it owns reception (`take_reception()`): canopen's notifier thread is
  stopped and `read()` dispatches every queued frame (TPDO feedback into `AxisLink`, heartbeats,
  EMCY, SDO replies for a command thread) through canopen's own listener. No receive thread then
  competes with the loop for the GIL. A TPDO answers the newest SYNC on the bus before it (its
  receive stamp against the SYNC's: one read after the loop sent the next SYNC still counts to its
  own), or with counters the SYNC it names; a drive that answers outside its synchronous window
  (0x1007) sends nothing. SDO is never used from the cyclic path.
"""

from __future__ import annotations

import logging
import struct
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import canopen
from canopen.profiles.p402 import BaseNode402, State402
from canopen.sdo.exceptions import SdoError

from gateway.canbus import open_bus
from gateway.cia import (
    MODE_CSP,
    NMT_ENTER_PRE_OPERATIONAL,
    NMT_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_START,
    NMT_STATES,
    SYNC_COUNTER_OVERFLOW,
)
from gateway.config import AXIS_NAMES, CellConfig
from gateway.errors import CellgateError

from .layout import CONTROLWORD, PdoLayout, layout_of

log = logging.getLogger(__name__)

_INT32 = struct.Struct("<i")


class MasterError(CellgateError, RuntimeError):
    """A CANopen service that failed; the message names the node, the axis and what was expected."""


def drive_state(statusword: int) -> str:
    """CiA 402 state name of a statusword (canopen's State402 masks)."""
    for state, (mask, bits) in State402.SW_MASK.items():
        if statusword & mask == bits:
            return state
    return "UNKNOWN"


@dataclass
class Emergency:
    """One EMCY received from a drive."""

    node_id: int
    axis: str
    code: int
    register: int
    description: str
    monotonic_ns: int

    def __str__(self) -> str:
        what = f", {self.description}" if self.description else ""
        return f"EMCY 0x{self.code:04X}{what} (error register 0x{self.register:02X})"


@dataclass
class AxisLink:
    """One drive as the cyclic path sees it: PDO variables to write, feedback kept by callbacks.

    Feedback fields are written where frames are dispatched (the loop's `Master.read()`, or canopen's
    notifier thread outside the cyclic phase) and read by other threads too; each is a single Python
    object assignment, so a reader sees either the old or the new value.
    """

    axis: str
    node: BaseNode402
    actual: int = 0
    statusword: int = 0
    feedback_sync: int = -1
    """SYNC number (Master.sync_count) the last position feedback answered."""
    feedback_at: int = -1
    """Master.sync_count when it arrived: a drive that answers late is behind, not silent."""
    heartbeat_ns: int = 0
    """time.monotonic_ns() of the last heartbeat or boot-up (wall time even under a stepped clock)."""
    nmt_state: int = -1
    emergencies: deque = field(default_factory=lambda: deque(maxlen=32))
    target_var: object = None
    target_pdo: object = None
    target_msg: can.Message | None = None
    target_offset: int = 0
    counter_offset: int | None = None
    """Byte offset of the set-point counter 0x2001:1 in the target's RPDO (a counted layout)."""
    control_pdo: object = None
    control_sent: bytes = b""
    active: bool = True
    """False while the node is being (re)configured: the cycle sends it nothing."""

    @property
    def node_id(self) -> int:
        return self.node.id

    @property
    def state(self) -> str:
        return drive_state(self.statusword)

    @property
    def label(self) -> str:
        return f"node {self.node_id} ({self.axis})"


SYNC_WINDOW_SHARE = 1.0
"""The synchronous window (0x1007) as a share of the cycle, where TPDOs name no SYNC: a drive that
answers later drops its TPDO (CiA 301) rather than send it after the next SYNC, where the master
would read it as the answer to that one. Not less: the simulated drives in the gateway's process
answer after the loop's own work in each cycle, at 2-3 ms of a 4 ms cycle on a loaded machine, and
such an answer, read after the loop sent the next SYNC, still counts to its own SYNC by its
receive stamp. With counters (a counted layout) the window is 0: every answer names its SYNC."""


class Master:
    """CANopen master of the five axis drives on one bus."""

    def __init__(
        self,
        cfg: CellConfig,
        bus: can.BusABC | None = None,
        layout: PdoLayout | None = None,
        wall_clock: bool = True,
    ):
        """wall_clock False (simulated time, a stepped loop): no synchronous window, whose length is
        wall-clock time, and the loop waits for every answer before it goes on anyway."""
        self.cfg = cfg
        self.layout = layout or layout_of(cfg)
        self.wall_clock = wall_clock
        self._own_bus = bus is None
        self._bus = bus
        self.network = canopen.Network()
        self.links: list[AxisLink] = []
        self.network.NOTIFIER_CYCLE = 0.1  # its thread stops within this when the loop takes reception
        self.sync_count = 0
        self._heartbeat_task = None
        # the SYNCs, prebuilt: one per counter value (1..overflow) in a counted layout, else one empty
        counters = range(1, SYNC_COUNTER_OVERFLOW + 1) if self.layout.counted else (None,)
        self._sync_msgs = [
            can.Message(arbitration_id=0x80, data=b"" if c is None else bytes([c]), is_extended_id=False)
            for c in counters
        ]
        self.sync_counter = 0
        """The newest SYNC's counter (0: none yet, or a SYNC without a counter)."""
        self._sync_task = None
        self.kernel_sync = False
        self.last_sync_ns = 0
        self.last_sync_stamp = 0.0
        """Wall-clock stamp of the newest SYNC: the kernel's receive stamp of a kernel-timed one read
        back, or the time just before `sync()` sent it. A TPDO stamped earlier answers the SYNC before."""
        self._last_read_ns = 0
        self._read_slack_ns = round(2 * cfg.cycle_s * 1e9)

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> Master:
        """Connect the bus and create the nodes from the EDS."""
        if self._bus is None:
            self._bus = open_bus(self.cfg.can)
        self.network.bus = self._bus
        self.network.connect()
        eds = str(self.cfg.resolve(self.cfg.drives.eds))
        for axis in AXIS_NAMES:
            node = BaseNode402(self.cfg.axes[axis].node_id, eds)
            self.network.add_node(node)
            link = AxisLink(axis, node)
            self.links.append(link)
            self.network.subscribe(0x700 + node.id, self._heartbeat_cb(link))
            node.emcy.add_callback(self._emcy_cb(link))
            node.sdo.RESPONSE_TIMEOUT = self.cfg.gateway.sdo_timeout_s
        return self

    def close(self) -> None:
        """Stop the gateway heartbeat and disconnect (the bus is shut down only if we opened it)."""
        self.stop_kernel_sync()
        if self._heartbeat_task is not None:
            self._heartbeat_task.stop()
            self._heartbeat_task = None
        if self.network.notifier is not None:
            self.network.notifier.stop(1.0)
            self.network.notifier = None
        if self._own_bus and self._bus is not None:
            self._bus.shutdown()
        self._bus = None

    def boot(self, links: list[AxisLink] | None = None) -> None:
        """Reset communication of the nodes and wait for each one's boot-up or heartbeat."""
        links = links if links is not None else self.links
        start = time.monotonic_ns()
        for link in links:
            self.network.send_message(0, [NMT_RESET_COMMUNICATION, link.node_id])
        timeout = self.cfg.gateway.boot_timeout_s
        deadline = start + int(timeout * 1e9)
        while True:
            missing = [link for link in links if link.heartbeat_ns <= start]
            if not missing:
                return
            if time.monotonic_ns() > deadline:
                names = ", ".join(link.label for link in missing)
                raise MasterError(f"boot: no boot-up or heartbeat within {timeout:g} s from {names}")
            time.sleep(0.005)

    def configure(self, links: list[AxisLink] | None = None) -> None:
        """SDO configuration of each node in pre-operational (see the module docstring)."""
        for link in links if links is not None else self.links:
            try:
                self._configure_node(link)
            except (SdoError, MasterError) as exc:
                raise MasterError(f"configure {link.label}: {exc}") from exc

    def start(self, links: list[AxisLink] | None = None) -> None:
        """NMT start; wait until each node's heartbeat reports OPERATIONAL."""
        links = links if links is not None else self.links
        for link in links:
            link.node.nmt.send_command(NMT_START)
        deadline = time.monotonic() + self.cfg.gateway.boot_timeout_s
        while any(link.nmt_state != NMT_OPERATIONAL for link in links):
            if time.monotonic() > deadline:
                bad = ", ".join(
                    f"{link.label} is {NMT_STATES.get(link.nmt_state, link.nmt_state)}"
                    for link in links
                    if link.nmt_state != NMT_OPERATIONAL
                )
                raise MasterError(
                    f"NMT start: not OPERATIONAL within {self.cfg.gateway.boot_timeout_s:g} s: {bad}"
                )
            time.sleep(0.005)

    def start_heartbeat(self) -> None:
        """Produce the gateway's heartbeat (node gateway.node_id, OPERATIONAL) for the drives to consume."""
        g = self.cfg.gateway
        self._heartbeat_task = self.network.send_periodic(
            0x700 + g.node_id, bytes([NMT_OPERATIONAL]), g.heartbeat_ms / 1000.0
        )

    # -- CiA 402 sequencing (command thread; needs the cyclic SYNC running) ---------------------
    def enable(self, links: list[AxisLink] | None = None) -> None:
        """Bring each drive to OPERATION ENABLED, one transition at a time with its own timeout."""
        for link in links if links is not None else self.links:
            self._sequence(link, "OPERATION ENABLED")

    def disable(self, links: list[AxisLink] | None = None) -> None:
        """Shut down then disable voltage: each drive ends in SWITCH ON DISABLED."""
        for link in links if links is not None else self.links:
            if link.state in ("OPERATION ENABLED", "SWITCHED ON", "QUICK STOP ACTIVE", "READY TO SWITCH ON"):
                self._sequence(link, "SWITCH ON DISABLED")

    def _sequence(self, link: AxisLink, goal: str) -> None:
        timeout = self.cfg.gateway.enable_timeout_s
        for _ in range(8):
            state = link.state
            if state == goal:
                return
            if (state, goal) in State402.TRANSITIONTABLE:
                nxt = goal
            elif goal == "SWITCH ON DISABLED":
                raise MasterError(f"{link.label}: cannot go from {state} to {goal}")
            else:
                nxt = State402.next_state_indirect(state)
            if state == "FAULT":
                # Fault reset acts on a rising edge of bit 7: clear it for a few cycles first.
                link.node.controlword = 0
                time.sleep(3 * self.cfg.cycle_s)
            try:
                link.node.controlword = State402.TRANSITIONTABLE[(state, nxt)]
            except KeyError as exc:
                raise MasterError(f"{link.label}: no CiA 402 transition from {state} toward {goal}") from exc
            deadline = time.monotonic() + timeout
            while link.state != nxt:
                if time.monotonic() > deadline:
                    raise MasterError(
                        f"{link.label}: {state} -> {nxt} not confirmed within {timeout:g} s "
                        f"(statusword 0x{link.statusword:04X}, {link.state})"
                    )
                time.sleep(0.001)
        raise MasterError(f"{link.label}: did not reach {goal} (stuck in {link.state})")

    # -- cyclic path: non-blocking ---------------------------------------------------------
    def write_targets(self, counts) -> None:
        """Target positions into the RPDOs and send them (the controlword PDO only when it changed).

        The frames are prebuilt can.Messages updated in place: the controlword bytes come from
        canopen's PDO map (where BaseNode402 writes it), the INTEGER32 target is packed at its
        mapped offset. One bus.send per frame under the network's send lock, nothing allocated.
        """
        bus, lock = self._bus, self.network.send_lock
        counter = self.next_counter
        for link, value in zip(self.links, counts):
            if not link.active:
                continue
            msg = link.target_msg
            msg.data[:] = link.target_pdo.data
            _INT32.pack_into(msg.data, link.target_offset, value)
            if link.counter_offset is not None:
                msg.data[link.counter_offset] = counter
            with lock:
                bus.send(msg)
            if link.control_pdo is not None:
                data = bytes(link.control_pdo.data)
                if data != link.control_sent:
                    link.control_pdo.transmit()
                    link.control_sent = data

    def start_kernel_sync(self, period_s: float) -> None:
        """Kernel-timed SYNC: socketcan's broadcast manager sends it every period (python-can
        send_periodic); the loop follows the SYNCs it receives back (CAN loopback)."""
        self.network.subscribe(0x80, self._on_sync)
        msgs = self._sync_msgs  # the broadcast manager sends a sequence in turn: the counter
        self._sync_task = self._bus.send_periodic(msgs if len(msgs) > 1 else msgs[0], period_s)
        self.kernel_sync = True

    def stop_kernel_sync(self) -> None:
        if self._sync_task is not None:
            self._sync_task.stop()
            self._sync_task = None
            self.network.unsubscribe(0x80, self._on_sync)

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.last_sync_ns = time.monotonic_ns()
        self.last_sync_stamp = timestamp
        self.sync_count += 1
        self.sync_counter = data[0] if data else 0

    def wait_sync(self, after: int, timeout_s: float) -> bool:
        """Read the bus until a SYNC after number `after` has been seen (kernel-timed SYNC only)."""
        return self.read(lambda: self.sync_count > after, timeout_s)

    @property
    def next_counter(self) -> int:
        """The counter of the SYNC after the newest one seen: what a set-point written now is for."""
        return self.sync_counter % SYNC_COUNTER_OVERFLOW + 1

    def sync(self) -> None:
        """Produce one SYNC (a prebuilt frame)."""
        self.last_sync_stamp = time.time()  # before the send: a TPDO stamped earlier answers the last
        self.sync_count += 1
        msgs = self._sync_msgs
        if len(msgs) > 1:
            self.sync_counter = self.next_counter
            msg = msgs[self.sync_counter - 1]
        else:
            msg = msgs[0]
        with self.network.send_lock:
            self._bus.send(msg)

    def wait_feedback(self, timeout_s: float) -> bool:
        """Read the bus until every node that answered the previous SYNC has answered the last one.

        Only for a stepped clock: a silent node is waited for once, then no more, so the other
        drives keep getting their SYNC in time.
        """
        target = self.sync_count
        # a node whose TPDOs name their SYNC may be behind by several (its thread not yet through
        # the SYNCs queued for it): waited for while it answers at all
        behind = 1 if not self.layout.counted else SYNC_COUNTER_OVERFLOW // 4
        waiting = [link for link in self.links if link.feedback_sync >= target - behind]
        return self.read(lambda: all(link.feedback_sync >= target for link in waiting), timeout_s)

    # -- reception in the cyclic phase ------------------------------------------------------------
    def take_reception(self) -> None:
        """From now on the calling thread receives, through `read()`: stop canopen's notifier thread."""
        self._last_read_ns = 0
        if self.network.notifier is not None:
            self.network.notifier.stop(2 * self.network.NOTIFIER_CYCLE + 1.0)
            self.network.notifier = None

    def give_reception(self) -> None:
        """Back to canopen's notifier thread (for boot, SDO configuration and shutdown)."""
        if self.network.notifier is None and self._bus is not None:
            net = self.network
            net.notifier = can.Notifier(self._bus, net.listeners, net.NOTIFIER_CYCLE)

    def read(self, until: Callable[[], bool] | None = None, timeout_s: float = 0.0, limit: int = 256) -> bool:
        """Dispatch the frames the bus holds (at most `limit`) through canopen's listener.

        Without `until`: only what is queued now, never waiting. With `until` (a no-argument
        predicate): also wait, up to `timeout_s`, for frames until it holds; returns whether it does.
        The limit bounds the time a flooded bus can take from the cycle; the rest waits its turn.
        """
        bus, listeners = self._bus, self.network.listeners
        self._excuse_stall()
        deadline = time.monotonic() + timeout_s if until is not None else None
        try:
            for _ in range(limit):
                if until is not None and until():
                    return True
                # not waiting: no clock read per frame (each a trapped system call inside UML)
                msg = bus.recv(0.0 if deadline is None else max(0.0, deadline - time.monotonic()))
                if msg is None:  # nothing queued, and no time left to wait
                    break
                for listener in listeners:
                    listener.on_message_received(msg)
            return until is None or until()
        finally:
            self._last_read_ns = time.monotonic_ns()  # time spent reading is listening time

    def _excuse_stall(self) -> None:
        """A heartbeat's age counts only the time the gateway was listening.

        When this process (or the whole machine) stalled between two reads for longer than two
        cycles, nobody read the bus: the drives' heartbeats of that time are not late, they were
        not read, or (the machine stalled) not sent. Every link's last heartbeat is moved on by the
        gap, so a stall of the PC is never taken for a silent drive; a drive that really fell silent
        is still caught within the heartbeat timeout of listening time.
        """
        now = time.monotonic_ns()
        gap = now - self._last_read_ns - self._read_slack_ns if self._last_read_ns else 0
        if gap > 0:
            for link in self.links:
                link.heartbeat_ns += gap

    # -- callbacks (where frames are dispatched: read() or canopen's notifier) -------------------
    def _heartbeat_cb(self, link: AxisLink):
        def on_heartbeat(can_id: int, data: bytearray, timestamp: float) -> None:
            if data:
                link.nmt_state = data[0] & 0x7F
                link.heartbeat_ns = time.monotonic_ns()

        return on_heartbeat

    def _emcy_cb(self, link: AxisLink):
        def on_emcy(entry) -> None:
            if entry.code & 0xFF00:  # 0x00xx is "error reset / no error"
                link.emergencies.append(
                    Emergency(
                        link.node_id,
                        link.axis,
                        entry.code,
                        entry.register,
                        entry.get_desc(),
                        time.monotonic_ns(),
                    )
                )

        return on_emcy

    def _tpdo_cb(self, link: AxisLink):
        values = link.node.tpdo_values

        def on_tpdo(pdo_map) -> None:
            # BaseNode402's own callback has already updated tpdo_values for this map.
            link.statusword = values.get(0x6041, link.statusword)
            if 0x6064 in values:
                link.actual = values[0x6064]
                counter = values.get(0x2001)  # the SYNC it sampled at, in a counted layout
                link.feedback_at = self.sync_count
                if counter is not None:
                    behind = (self.sync_counter - counter) % SYNC_COUNTER_OVERFLOW
                else:  # the SYNC before it on the bus: it may be read after the loop sent the next
                    stamp = pdo_map.timestamp
                    behind = int(stamp is not None and stamp < self.last_sync_stamp)
                link.feedback_sync = self.sync_count - behind

        return on_tpdo

    # -- configuration ------------------------------------------------------------------------
    def _configure_node(self, link: AxisLink) -> None:
        node, axis_cfg, g = link.node, self.cfg.axes[link.axis], self.cfg.gateway
        node.nmt.send_command(NMT_ENTER_PRE_OPERATIONAL)
        sdo = node.sdo
        sdo[0x6060].raw = MODE_CSP
        if 0x1006 in node.object_dictionary:  # communication cycle period: the SYNC period, us
            sdo[0x1006].raw = round(self.cfg.cycle_ms * 1000)
        if 0x1007 in node.object_dictionary:  # synchronous window, us: see SYNC_WINDOW_SHARE
            share = SYNC_WINDOW_SHARE if self.wall_clock and not self.layout.counted else 0.0
            sdo[0x1007].raw = round(self.cfg.cycle_ms * 1000 * share)
        sdo[0x1017].raw = round(g.heartbeat_ms)
        if 0x1016 in node.object_dictionary:
            sdo[0x1016][1].raw = (g.node_id << 16) | round(g.heartbeat_timeout_ms)
        cpu = axis_cfg.counts_per_unit
        sdo[0x6065].raw = round(axis_cfg.following_error_window * cpu)
        sdo[0x607D][1].raw = round(axis_cfg.min * cpu)
        sdo[0x607D][2].raw = round(axis_cfg.max * cpu)
        if self.layout.counted:  # how many SYNCs the drive bridges without a set-point
            sdo[0x2001][2].raw = self.cfg.extrapolation_cycles
        old_cw = node.rpdo_pointers[0x6040].raw if 0x6040 in node.rpdo_pointers else 0
        node.pdo.read()
        for maps, specs in ((node.rpdo.map, self.layout.rpdos), (node.tpdo.map, self.layout.tpdos)):
            wanted = {spec.number: spec for spec in specs}
            for number, pdo_map in maps.items():
                spec = wanted.get(number)
                pdo_map.clear()
                if spec is not None:
                    for index, subindex, bits in spec.objects:
                        pdo_map.add_variable(index, subindex, bits)
                    pdo_map.trans_type = spec.trans_type
                pdo_map.enabled = spec is not None
                pdo_map.save()
        for pdo_map in node.tpdo.map.values():
            pdo_map.callbacks.clear()  # a reconfiguration must not stack callbacks
        node.rpdo_pointers.clear()  # point BaseNode402 at the new map's variables
        node.tpdo_pointers.clear()
        node.tpdo_values.clear()
        node.setup_pdos(upload=False)
        node.rpdo_pointers[0x6040].raw = old_cw  # a reconfigured, still enabled drive stays enabled
        self._bind_cyclic(link)

    def _bind_cyclic(self, link: AxisLink) -> None:
        """Find the PDO variables the cycle writes and hook the feedback callbacks."""
        node = link.node
        link.target_var = node.rpdo_pointers[0x607A]
        link.target_pdo = link.target_var.pdo_parent
        link.target_offset = link.target_var.offset // 8
        counter = node.rpdo_pointers.get(0x2001)
        link.counter_offset = (
            counter.offset // 8 if counter is not None and counter.pdo_parent is link.target_pdo else None
        )
        link.target_msg = can.Message(
            arbitration_id=link.target_pdo.cob_id, data=bytearray(link.target_pdo.data), is_extended_id=False
        )
        control = node.rpdo_pointers[CONTROLWORD[0]].pdo_parent
        link.control_pdo = None if control is link.target_pdo else control
        link.control_sent = b""
        callback = self._tpdo_cb(link)
        for pdo_map in node.tpdo.map.values():
            if pdo_map.enabled:
                pdo_map.add_callback(callback)
        # canopen subscribes RPDO maps for reception too. A master never takes its RPDOs' content
        # from the bus: where the bus echoes a process's own frames (udp_multicast), the echo of the
        # last cycle's frame would overwrite a controlword just set, and the drive never sees it.
        for pdo_map in node.rpdo.map.values():
            if pdo_map.on_message in self.network.subscribers.get(pdo_map.cob_id, ()):
                self.network.unsubscribe(pdo_map.cob_id, pdo_map.on_message)
