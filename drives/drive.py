"""One simulated CiA 402 servo drive on a canopen LocalNode, filling the LocalNode's gaps.

The LocalNode gives the SDO server, the NMT slave with its heartbeat producer, and the EMCY
producer. This module adds what a drive needs beyond that: received RPDOs are written into the
dictionary (synchronous ones at the next SYNC), TPDOs are sent on SYNC per their transmission type,
PDOs and SDO are gated by the NMT state, the PDO configuration is re-read whenever the master
rewrites it over SDO, NMT resets reboot the node, and the CiA 402 state machine and motor model
run on the SYNC clock. The drive works in encoder counts; `AxisConfig` supplies the scaling.

Set-point extrapolation (0x2001), as drives with a cyclic mode offer it in some form: with the
set-point counter 0x2001:1 mapped in a synchronous RPDO and the SYNC carrying its counter, each
CSP target names the SYNC it is for. At every SYNC the demand is the newest set-point, extrapolated
over its age in SYNCs (0 when it came in time) at the velocity between the last two set-points, for
at most 0x2001:2 SYNCs; beyond that it holds where that extrapolation ends, also when the set-point
itself came that late. The velocity is taken over the SYNCs in which the master's plan advanced
(not those it held). A late master thus costs the axis neither a stop nor a double step, and a
set-point that came after its SYNC still counts; the gateway keeps its plan on the SYNCs
(gateway.rt.loop).

The synchronous window (CiA 301 0x1007, us, 0 = none): a SYNC this simulator handles later than
that after the bus received it gets no synchronous TPDO. A real drive answers within microseconds;
this process, starved of CPU, answered SYNCs 1-7 periods late for seconds inside UML, and without
a counter in the TPDO the master took each answer for that of its newest SYNC (a following error
off by whole cycles of motion, for as long as the backlog lasted). CiA 301 lets a producer drop
synchronous TPDOs outside the window; the master then sees a missing answer, not a wrong one.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import canopen
from canopen.sdo import SdoAbortedError

from gateway.cia import (
    CW_HALT,
    MODE_CSP,
    MODE_PP,
    NMT_ENTER_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    NMT_STOP,
    SW_OMS12,
    SW_OMS13,
    SW_REMOTE,
    SW_TARGET_REACHED,
    SYNC_COUNTER_OVERFLOW,
)
from gateway.config import AxisConfig
from gateway.config.simulation import DrivesConfig

from .cia402 import State, StateMachine
from .motor import Motor, Profile
from .pdocodec import PdoCodec

# Error codes (0x603F and EMCY), CiA 301 / CiA 402.
ERR_FOLLOWING = 0x8611  # following error beyond 0x6065 for longer than 0x6066
ERR_SOFT_LIMIT = 0x8612  # reference limit: target outside the software position limits 0x607D
ERR_STEP = 0x8400  # velocity: a CSP target step faster than the axis can move (0x607F)
ERR_SYNC_LOSS = 0x8700  # sync controller: no SYNC for drives.sync_loss_periods periods
ERR_HEARTBEAT = 0x8130  # life guard / heartbeat consumer (0x1016) timeout
ERR_PDO_LENGTH = 0x8210  # PDO not processed: length error
ERROR_NAMES = {
    ERR_FOLLOWING: "following error",
    ERR_SOFT_LIMIT: "software position limit",
    ERR_STEP: "target step beyond the axis's speed",
    ERR_SYNC_LOSS: "loss of SYNC",
    ERR_HEARTBEAT: "heartbeat consumer timeout",
    ERR_PDO_LENGTH: "PDO length error",
}
# Error register (0x1001) bits per error: generic (bit 0) plus the class.
_REGISTER = {ERR_SYNC_LOSS: 0x11, ERR_HEARTBEAT: 0x11, ERR_PDO_LENGTH: 0x11}
_MOTION_REGISTER = 0x21  # generic + device profile specific

FOREVER = 0xFFFF  # 0x2000:3 value that drops every TPDO

# A SYNC that reaches the drive more than this long after the bus received it has hundreds of newer
# SYNCs queued behind it: the simulator process was starved of CPU (a real drive never is). It skips
# the TPDOs of such SYNCs, so an overloaded simulator drops feedback, as a master would see from a
# failing drive, and catches up, instead of working through a growing backlog and answering every
# controlword seconds late (12 s in a loaded UML). Stalls of a process sharing its GIL with the
# drives (the in-process demo: ~100 ms) stay below it: their late TPDOs still count as feedback.
STALE_SYNC_S = 0.5

_ABORT_RANGE = 0x06090030  # value range of parameter exceeded
_ABORT_MAPPING = 0x06040041  # object cannot be mapped to the PDO
_ABORT_PDO_LENGTH = 0x06040042  # number and length of mapped objects exceed the PDO length
_ABORT_INCOMPATIBLE = 0x06040043  # general parameter incompatibility

# Objects the drive computes on read (the LocalNode's store holds everything else).
_LIVE = {0x6041, 0x6061, 0x6062, 0x6064, 0x606C, 0x60F4, 0x603F, 0x1001, 0x1003, 0x2000}
_SAMPLE_COUNTER = (0x2001, 3)  # the SYNC counter a TPDO samples at (the rest of 0x2001 is stored)


class FrameClock:
    """The wall and monotonic clocks, read once per received frame and shared by every drive the
    frame reaches: a SYNC reaches all five. Inside UML each clock read is a system call of about
    90 us, and two per drive per SYNC were a tenth of the drives' CPU at the 8 ms cycle. The drives
    of one SYNC act at one instant, as drives on their own hardware would."""

    def __init__(self) -> None:
        self._stamp = -1.0
        self._now = (0.0, 0.0)

    def at(self, stamp: float) -> tuple[float, float]:
        """(time.time(), time.monotonic()) when the frame received at `stamp` (> 0) is handled."""
        if stamp <= 0 or stamp != self._stamp:
            self._stamp, self._now = stamp, (time.time(), time.monotonic())
        return self._now


@dataclass
class TpdoPlan:
    """One enabled TPDO: its canopen map (layout from the dictionary) and SYNC bookkeeping."""

    pdo: canopen.pdo.PdoMap
    every: int  # transmission type 1..240: every n-th SYNC; 0: on SYNC when changed; -1: event-driven
    codec: PdoCodec | None
    count: int = 0
    last: bytes = b""


class SimDrive:
    """A simulated servo drive for one axis (node id, scaling and limits from `axis`)."""

    def __init__(
        self,
        name: str,
        axis: AxisConfig,
        drives: DrivesConfig,
        cycle_s: float,
        eds: Path,
        clock: FrameClock | None = None,
    ):
        self.name = name
        self.clock = clock or FrameClock()
        self.axis = axis
        self.cfg = drives
        self.cycle_s = cycle_s
        self.node = canopen.LocalNode(axis.node_id, canopen.import_od(str(eds), axis.node_id))
        self.od = self.node.object_dictionary
        cpu = axis.counts_per_unit
        self.motor = Motor(drives.following_lag_s, axis.vmax * cpu, axis.amax * cpu)
        self.profile = Profile()
        self.sm = StateMachine()
        self.lock = threading.RLock()
        self.network: canopen.Network | None = None
        self._p: dict[tuple[int, int], int] = {}  # decoded parameters, kept in step with the store
        self._tpdos: list[TpdoPlan] = []
        self._event_tpdos: list[TpdoPlan] = []  # transmission type 254/255: sent when they change
        self._sync_rpdos: list[canopen.pdo.PdoMap] = []
        self._rpdo_codecs: dict[int, PdoCodec | None] = {}  # by id() of the RPDO's map
        self._pending: set[int] = set()  # COB-IDs of synchronous RPDOs received since the last SYNC
        self._sync_cob: int | None = None
        self._master_cob: int | None = None
        self._delayed: queue.SimpleQueue = queue.SimpleQueue()  # (due, cob_id, frame) of delayed TPDOs
        self._delayer: threading.Thread | None = None
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        for rpdo in self.node.rpdo.values():
            rpdo.add_callback(self._on_rpdo)
        self._reset_process()
        self.silenced = False
        self.sync_count = 0
        self.tpdo_sent = 0
        self.stale_syncs = 0
        self.window_syncs = 0
        self.bridged_syncs = 0
        self._counted = False  # a synchronous RPDO maps the set-point counter 0x2001:1
        self.on_fault: Callable[[SimDrive, int], None] | None = None

    # ----- process state -------------------------------------------------------------------------

    def _reset_process(self) -> None:
        """Power-on values of everything the drive computes (the motor keeps its position)."""
        self.sm = StateMachine()
        self.mode = MODE_CSP
        self.controlword = 0
        self.target = self.motor.counts  # last received 0x607A
        self.target_fresh = False  # received since the last SYNC
        self.demand = float(self.motor.counts)  # position demand the loop follows
        self.error_code = 0
        self.error_register = 0
        self.errors: list[int] = []  # 0x1003 history, newest first
        self.fe_time = 0.0
        self.following_error = 0
        self.target_reached = True
        self.setpoint_ack = False
        self.last_sync = time.monotonic()
        self.last_tick = self.last_sync
        self.enabled_at = 0.0
        self.master_seen = 0.0
        self.tpdo_delay_s = 0.0
        self.tpdo_drop = 0
        self.setpoint_counter = 0  # 0x2001:1 of the newest RPDO
        self.sync_counter: int | None = None  # the SYNC's CiA 301 counter, None if it carries none
        self._reset_extrapolation()

    def _reset_extrapolation(self) -> None:
        self.setpoint: tuple[int, int] | None = None  # (counter, target) of the newest set-point
        self.setpoint_velocity = 0.0  # counts per SYNC, between the last two set-points
        self.setpoint_age = 0  # SYNCs since the newest set-point's own, at the last SYNC

    @property
    def state(self) -> State:
        return self.sm.state

    @property
    def position(self) -> int:
        """Position actual value 0x6064, counts."""
        return self.motor.counts

    @property
    def statusword(self) -> int:
        sw = self.sm.state.value | SW_REMOTE
        if self.sm.enabled:
            if self.mode == MODE_CSP:
                sw |= SW_OMS12  # target position is followed
            elif self.setpoint_ack:
                sw |= SW_OMS12
        if abs(self.following_error) > self._p[(0x6065, 0)]:
            sw |= SW_OMS13
        if self.target_reached:
            sw |= SW_TARGET_REACHED
        return sw

    @property
    def nmt_state(self) -> str:
        return self.node.nmt.state

    def snapshot(self) -> dict:
        """The drive's state for tests, the runtime control and `cellgate drives` status lines."""
        with self.lock:
            return {
                "axis": self.name,
                "node_id": self.node.id,
                "nmt": self.nmt_state,
                "state": self.sm.state.label,
                "statusword": self.statusword,
                "mode": self.mode,
                "target": self.target,
                "demand": round(self.demand),
                "position": self.motor.counts,
                "velocity": self.motor.velocity_counts,
                "following_error": self.following_error,
                "error_code": self.error_code,
                "silenced": self.silenced,
                "tpdo_delay_ms": round(self.tpdo_delay_s * 1000),
                "tpdo_drop": self.tpdo_drop,
                "syncs": self.sync_count,
                "stale_syncs": self.stale_syncs,
                "window_syncs": self.window_syncs,
                "bridged_syncs": self.bridged_syncs,
            }

    # ----- bus attachment and NMT ----------------------------------------------------------------

    def attach(self, network: canopen.Network) -> None:
        """Join `network`; SDO requests go through the NMT gate, NMT resets reboot the node."""
        self.network = network
        self._sync_cob = self._master_cob = None
        network.add_node(self.node)
        sdo = self.node.sdo
        network.unsubscribe(sdo.rx_cobid, sdo.on_request)
        network.subscribe(sdo.rx_cobid, self._on_sdo)
        network.subscribe(0, self._on_nmt)  # after NmtSlave.on_command, which set the state

    def detach(self) -> None:
        with self.lock:
            if self._delayer is not None:
                self._delayed.put(None)
                self._delayer = None
            self.node.nmt.stop_heartbeat()
            if self.network is not None:  # so the node can join a network again (restart)
                self.network.subscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
                self.node.remove_network()
                self.network = None

    def boot(self) -> None:
        """Reset application: dictionary to its defaults plus the axis config, then boot-up."""
        with self.lock:
            self.node.data_store.clear()
            self._reset_process()
            self._defaults()
            self.sm.power_up()
            self._reboot()

    def _reset_communication(self) -> None:
        with self.lock:
            for index in [i for i in self.node.data_store if i < 0x2000]:
                del self.node.data_store[index]
            self._defaults(communication_only=True)
            self._reboot()

    def _reboot(self) -> None:
        self.node.nmt.stop_heartbeat()
        self._read_pdo_config()
        self._sync_cob = self._resubscribe(self._sync_cob, self._p[(0x1005, 0)] & 0x7FF, self._on_sync)
        self._master_cob = self._resubscribe(
            self._master_cob, heartbeat_consumer_cob(self._p[(0x1016, 1)]), self._on_master_heartbeat
        )
        if self.silenced:
            # silently in PRE-OPERATIONAL: canopen's NMT slave sends the boot-up message on entering
            # INITIALISING and starts the heartbeat on leaving it; by way of STOPPED it does neither
            self.node.nmt.send_command(NMT_STOP)
            self.node.nmt.send_command(NMT_ENTER_PRE_OPERATIONAL)
            return
        self.node.nmt.send_command(NMT_RESET_NODE)  # state INITIALISING: sends the boot-up message
        self.node.nmt.send_command(NMT_ENTER_PRE_OPERATIONAL)  # starts the heartbeat (0x1017)

    def _defaults(self, communication_only: bool = False) -> None:
        """Store the config-derived values (they differ per axis from the EDS defaults)."""
        ax, cpu = self.axis, self.axis.counts_per_unit
        values = {
            (0x1006, 0): round(self.cycle_s * 1e6),
            (0x1017, 0): round(self.cfg.heartbeat_ms),
            (0x1018, 4): self.node.id,
        }
        if not communication_only:
            values |= {
                (0x6065, 0): round(ax.following_error_window * cpu),
                (0x607D, 1): round(ax.min * cpu),
                (0x607D, 2): round(ax.max * cpu),
                (0x607F, 0): round(ax.vmax * cpu),
                (0x60C5, 0): round(ax.amax * cpu),
                (0x6085, 0): round(ax.amax * cpu),
                (0x6081, 0): round(ax.vmax * cpu / 2),
                (0x6083, 0): round(ax.amax * cpu / 2),
                (0x6084, 0): round(ax.amax * cpu / 2),
            }
        for (index, sub), value in values.items():
            self._store(index, sub, value)
        self._load_params()

    def _store(self, index: int, sub: int, value: int) -> None:
        obj = self.od[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[sub]
        self.node.data_store.setdefault(index, {})[sub] = obj.encode_raw(value)

    def _load_params(self) -> None:
        """Decode every stored or default numeric value into the parameter cache."""
        for index, obj in self.od.items():
            if index in _LIVE or not isinstance(index, int):
                continue
            subs = [obj] if isinstance(obj, canopen.objectdictionary.ODVariable) else list(obj.values())
            for var in subs:
                if var.data_type in canopen.objectdictionary.NUMBER_TYPES:
                    raw = self.node.get_data(var.index, var.subindex)
                    self._p[(var.index, var.subindex)] = var.decode_raw(raw)
        self.mode = self._p[(0x6060, 0)]
        self.sm.quick_stop_option = self._p[(0x605A, 0)]

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        cmd, node_id = data[0], data[1]
        if node_id not in (0, self.node.id):
            return
        if cmd == NMT_RESET_NODE:
            self.boot()
        elif cmd == NMT_RESET_COMMUNICATION:
            self._reset_communication()

    def _on_sdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        if self.node.nmt.state != "STOPPED":  # CiA 301: no SDO in STOPPED
            with self.lock:
                self.node.sdo.on_request(can_id, data, timestamp)

    # ----- the dictionary --------------------------------------------------------------------------

    def _on_read(self, index: int, subindex: int, od) -> int | None:
        if (index, subindex) == _SAMPLE_COUNTER:
            return self.sync_counter or 0
        if index not in _LIVE:
            return None
        if index == 0x6041:
            return self.statusword
        if index == 0x6064:
            return self.motor.counts
        if index == 0x6061:
            return self.mode
        if index == 0x6062:
            return round(self.demand)
        if index == 0x606C:
            return self.motor.velocity_counts
        if index == 0x60F4:
            return self.following_error
        if index == 0x603F:
            return self.error_code
        if index == 0x1001:
            return self.error_register
        if index == 0x2000:
            return (4, int(self.silenced), round(self.tpdo_delay_s * 1000), self.tpdo_drop, self.error_code)[
                subindex
            ]
        if subindex == 0:  # 0x1003
            return len(self.errors)
        return self.errors[subindex - 1] if subindex <= len(self.errors) else 0

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        """Every write through the LocalNode (SDO), before it is stored."""
        value = od.decode_raw(data) if od.data_type in canopen.objectdictionary.NUMBER_TYPES else None
        self._written(index, subindex, value, data)

    def _written(self, index: int, subindex: int, value: int | None, data: bytes) -> None:
        """Every write, SDO or PDO, before it is stored; raising SdoAbortedError refuses it."""
        if index == 0x6040:
            self._controlword(value)
        elif index == 0x607A:
            self._target(value)
        elif index == 0x6060:
            if value not in (MODE_PP, MODE_CSP):
                raise SdoAbortedError(_ABORT_RANGE)
            self._set_mode(value)
        elif index == 0x605A:
            if not 0 <= value <= 8:
                raise SdoAbortedError(_ABORT_RANGE)
            self.sm.quick_stop_option = value
        elif index == 0x1003:
            if value != 0:
                raise SdoAbortedError(_ABORT_RANGE)
            self.errors.clear()
        elif index == 0x2000:
            self._inject(subindex, value)
        elif index == 0x2001 and subindex == 1:
            self.setpoint_counter = value
        elif 0x1400 <= index < 0x1C00:  # PDO communication and mapping records
            if index & 0x200 and subindex == 0:
                self._check_mapping(index, value)
            self.node.data_store.setdefault(index, {})[subindex] = bytes(data)
            self._read_pdo_config()
        elif index == 0x1005:
            self._sync_cob = self._resubscribe(self._sync_cob, value & 0x7FF, self._on_sync)
        elif index == 0x1016 and subindex == 1:
            self._master_cob = self._resubscribe(
                self._master_cob, heartbeat_consumer_cob(value), self._on_master_heartbeat
            )
            self.master_seen = 0.0
        if value is not None:
            self._p[(index, subindex)] = value

    def _resubscribe(self, old: int | None, new: int | None, callback) -> int | None:
        net = self.network
        if old is not None and callback in net.subscribers.get(old, ()):
            net.unsubscribe(old, callback)
        if new is not None:
            net.subscribe(new, callback)
        return new

    def _check_mapping(self, index: int, count: int) -> None:
        """Validate a mapping record's entry count before it is enabled (CiA 301 PDO mapping rules)."""
        if count > 8:
            raise SdoAbortedError(_ABORT_PDO_LENGTH)
        bits = 0
        for sub in range(1, count + 1):
            entry = self._p.get((index, sub), 0)
            obj_index, obj_sub, size = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            try:
                obj = self.od[obj_index]
                var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[obj_sub]
            except KeyError as exc:
                raise SdoAbortedError(_ABORT_MAPPING) from exc
            if not var.pdo_mappable or size != len(var):
                raise SdoAbortedError(_ABORT_MAPPING)
            bits += size
        if bits > 64:
            raise SdoAbortedError(_ABORT_PDO_LENGTH)

    def _read_pdo_config(self) -> None:
        """Re-read every PDO's communication and mapping record from the dictionary (after a remap)."""
        net = self.network
        for maps in (self.node.rpdo, self.node.tpdo):
            for pdo in maps.values():
                if (
                    pdo.enabled
                    and pdo.cob_id in net.subscribers
                    and pdo.on_message in net.subscribers[pdo.cob_id]
                ):
                    net.unsubscribe(pdo.cob_id, pdo.on_message)
                pdo.read()
        for tpdo in self.node.tpdo.values():
            if tpdo.enabled:  # a TPDO never receives on its own COB-ID
                net.unsubscribe(tpdo.cob_id, tpdo.on_message)
        self._sync_rpdos = [p for p in self.node.rpdo.values() if p.enabled and p.trans_type <= 240]
        self._rpdo_codecs = {id(p): PdoCodec.of(p) for p in self.node.rpdo.values() if p.enabled}
        self._counted = any((v.index, v.subindex) == (0x2001, 1) for p in self._sync_rpdos for v in p.map)
        self._tpdos = [
            TpdoPlan(p, p.trans_type, PdoCodec.of(p))
            for p in self.node.tpdo.values()
            if p.enabled and p.trans_type <= 240
        ]
        self._event_tpdos = [
            TpdoPlan(p, -1, PdoCodec.of(p))
            for p in self.node.tpdo.values()
            if p.enabled and p.trans_type >= 254
        ]
        self._pending.clear()

    # ----- RPDO, SYNC and the cycle ------------------------------------------------------------------

    def _on_rpdo(self, pdo: canopen.pdo.PdoMap) -> None:
        """A received RPDO: synchronous ones wait for the next SYNC, event-driven ones act now."""
        if self.node.nmt.state != "OPERATIONAL":
            return
        if pdo.trans_type <= 240:
            self._pending.add(pdo.cob_id)
        else:
            with self.lock:
                self._apply(pdo)
                self._send_events()

    def _apply(self, pdo: canopen.pdo.PdoMap) -> None:
        """Write a received PDO's mapped values into the dictionary (through the write handlers)."""
        data = pdo.data
        if len(data) < (pdo.length + 7) // 8:
            self._emcy(ERR_PDO_LENGTH, self.error_register | 0x11)
            return
        codec = self._rpdo_codecs.get(id(pdo))
        if codec is None:
            for var in pdo.map:
                if var.length:
                    self.node.set_data(var.index, var.subindex, var.get_data())
            return
        store = self.node.data_store
        for entry, value in zip(codec.entries, codec.unpack(data), strict=True):
            chunk = bytes(data[entry.start : entry.end])
            self._written(entry.index, entry.subindex, value, chunk)
            store.setdefault(entry.index, {})[entry.subindex] = chunk

    def _on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        with self.lock:
            # The bus's receive timestamp is wall-clock time (python-can: kernel or time.time()).
            wall, now = self.clock.at(timestamp)
            age = wall - timestamp if timestamp > 0 else 0.0
            stale = age > STALE_SYNC_S
            # outside the synchronous window (0x1007): the master may already have the next SYNC,
            # and a TPDO without the SYNC's counter would read as the answer to that one
            window = self._p[(0x1007, 0)] * 1e-6
            late = stale or 0 < window < age
            self.sync_count += 1
            self.stale_syncs += stale
            self.window_syncs += late and not stale
            self.last_sync = now
            self.sync_counter = data[0] if data else None
            if self._pending:
                for pdo in self._sync_rpdos:
                    if pdo.cob_id in self._pending:
                        self._apply(pdo)
                self._pending.clear()
                if self._counted:
                    self._take_setpoint()
            if self.node.nmt.state == "OPERATIONAL" and not self.silenced:
                self._send_tpdos(send=not late)
            # CSP interpolation runs on the SYNC clock: every SYNC is one communication cycle period.
            self._advance(self.sync_period, now)
            self._send_events()

    @property
    def sync_period(self) -> float:
        """The communication cycle period (0x1006), s; the configured cycle while it is 0."""
        us = self._p[(0x1006, 0)]
        return us * 1e-6 if us > 0 else self.cycle_s

    def _send_tpdos(self, send: bool = True) -> None:
        """TPDOs sample the state at the SYNC, before the model integrates the following period.

        `send` False (a stale SYNC, or one handled after its synchronous window) keeps the
        every-n-th-SYNC counts running and sends nothing.
        """
        for plan in self._tpdos:
            plan.count += 1
            if plan.every and plan.count < plan.every:
                continue
            plan.count = 0
            if not send:
                continue
            frame = self._sample(plan)
            if plan.every == 0 and frame == plan.last:
                continue  # acyclic synchronous: only when changed
            plan.last = frame
            self._transmit(plan.pdo.cob_id, frame)

    def _send_events(self) -> None:
        """Event-driven TPDOs (254/255) go out when their content changes (and on entering OPERATIONAL)."""
        live = self.node.nmt.state == "OPERATIONAL" and not self.silenced
        for plan in self._event_tpdos:
            if not live:
                plan.last = b""
                continue
            frame = self._sample(plan)
            if frame != plan.last:
                plan.last = frame
                self._transmit(plan.pdo.cob_id, frame)

    def _sample(self, plan: TpdoPlan) -> bytes:
        pdo, codec = plan.pdo, plan.codec
        if codec is None:
            for var in pdo.map:
                if var.length:
                    var.set_data(self.node.get_data(var.index, var.subindex))
            return bytes(pdo.data)
        values = []
        for entry in codec.entries:
            value = self._on_read(entry.index, entry.subindex, entry.od)
            if value is None:  # stored (or the dictionary's default)
                value = entry.od.decode_raw(self.node.get_data(entry.index, entry.subindex))
            values.append(value)
        return codec.pack(values)

    def _transmit(self, cob_id: int, frame: bytes) -> None:
        """Send one TPDO frame, subject to the injected drop and delay."""
        if self.tpdo_drop:
            if self.tpdo_drop != FOREVER:
                self.tpdo_drop -= 1
            return
        self.tpdo_sent += 1
        if self.tpdo_delay_s > 0:
            self._later(self.tpdo_delay_s, cob_id, frame)
        else:
            self.network.send_message(cob_id, frame)

    def _later(self, delay: float, cob_id: int, frame: bytes) -> None:
        """Send a frame `delay` s from now, in order behind the frames already delayed."""
        if self._delayer is None:
            self._delayer = threading.Thread(
                target=self._run_delayed, name=f"tpdo-delay-{self.node.id}", daemon=True
            )
            self._delayer.start()
        self._delayed.put((time.monotonic() + delay, cob_id, frame))

    def _run_delayed(self) -> None:
        while (item := self._delayed.get()) is not None:
            due, cob_id, frame = item
            time.sleep(max(0.0, due - time.monotonic()))
            network = self.network
            if network is not None:
                network.send_message(cob_id, frame)

    def excuse(self, seconds: float) -> None:
        """The simulator stood still for `seconds`: its watchdogs do not count that time."""
        now = time.monotonic()
        with self.lock:  # never into the future: what arrived after the stall is already counted
            self.last_sync = min(self.last_sync + seconds, now)
            self.enabled_at = min(self.enabled_at + seconds, now)
            if self.master_seen:
                self.master_seen = min(self.master_seen + seconds, now)

    def poll(self, now: float) -> None:
        """Called by the drive set's clock between SYNCs: free-running ticks and the watchdogs."""
        with self.lock:
            period = self.sync_period
            if self.sm.enabled and self.mode == MODE_CSP:
                since = now - max(self.last_sync, self.enabled_at)
                if since > self.cfg.sync_loss_periods * period:
                    self._fault(ERR_SYNC_LOSS)
            hb = self._p.get((0x1016, 1), 0)
            if hb & 0xFFFF and self.master_seen and (now - self.master_seen) * 1000 > hb & 0xFFFF:
                self.master_seen = 0.0
                self._fault(ERR_HEARTBEAT)
            csp_enabled = self.sm.enabled and self.mode == MODE_CSP
            if not csp_enabled and now - self.last_tick > 1.5 * period:
                # No SYNC: the drive's own clock runs ramps and profiles. Enabled CSP waits for SYNC
                # (its interpolation is SYNC-locked) until the loss-of-SYNC fault.
                self._advance(min(now - self.last_tick, 3 * period), now)
            self._send_events()

    def _on_master_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        self.master_seen = self.clock.at(timestamp)[1]

    def _advance(self, dt: float, now: float) -> None:
        """One cycle of the drive: the position loop or the braking ramp, then the automatic transitions."""
        self.last_tick = now
        sm, motor = self.sm, self.motor
        if sm.enabled:
            if self.mode == MODE_CSP:
                self._latch_csp_target(dt)
            else:
                halt = bool(self.controlword & CW_HALT)
                vel = min(self._p[(0x6081, 0)], self._p[(0x607F, 0)])
                self.demand = self.profile.step(dt, vel, self._p[(0x6083, 0)], self._p[(0x6084, 0)], halt)
            if sm.enabled:
                motor.follow(self.demand, dt)
        elif sm.stopping:
            option = sm.quick_stop_option
            decel = (
                self._p[(0x6084, 0)]
                if option in (1, 5) and sm.state is State.QUICK_STOP_ACTIVE
                else self._p[(0x6085, 0)]
            )
            motor.brake(decel, dt)
            self.demand = motor.position
            sm.tick(motor.stopped)
        else:
            motor.hold()
            self.demand = motor.position
        self.following_error = round(self.demand) - motor.counts
        self._supervise(dt)
        if self.mode == MODE_PP:
            self.target_reached = self.profile.done and abs(self.following_error) <= 1
        else:
            self.target_reached = abs(self.target - motor.counts) <= max(1, self._p[(0x6065, 0)] // 100)

    def _take_setpoint(self) -> None:
        """The RPDO applied at this SYNC: the newest set-point, and the velocity since the one before,
        over the SYNCs in which the master's plan advanced: beyond the extrapolation limit the drive
        held, and the plan with it (gateway.rt.loop), so those SYNCs carry no motion."""
        new = (self.setpoint_counter, self.target)
        old = self.setpoint
        if old is not None and old[0] != new[0]:
            apart = (new[0] - old[0]) % SYNC_COUNTER_OVERFLOW
            held = max(0, apart - 1 - self._p[(0x2001, 2)])
            self.setpoint_velocity = (new[1] - old[1]) / (apart - held)
        self.setpoint = new

    def _latch_csp_target(self, dt: float) -> None:
        if self.node.nmt.state != "OPERATIONAL":  # no RPDO can come: hold, and go on from nothing older
            self._reset_extrapolation()
            return
        fresh, self.target_fresh = self.target_fresh, False
        target = self.target
        limit = self._p[(0x2001, 2)]
        if limit and self._counted and self.sync_counter is not None:
            if self.setpoint is None:
                return  # no set-point since enabling: hold
            counter, target = self.setpoint
            self.setpoint_age = age = (self.sync_counter - counter) % SYNC_COUNTER_OVERFLOW
            if age:
                self.bridged_syncs += 1
                # older than the limit: where its extrapolation stops, as the master's plan counts it;
                # also when it came that late itself (a write that a stalled master straddled)
                target = target + min(age, limit) * self.setpoint_velocity
        elif not fresh:
            return  # no target since the last: hold (after an extrapolation, not back to the old one)
        low, high = self._p[(0x607D, 1)], self._p[(0x607D, 2)]
        if self.setpoint_age:
            target = min(max(target, low), high)  # extrapolated: stop at the limits, not fault
        if not low <= target <= high:
            self._fault(ERR_SOFT_LIMIT)  # refused: the demand stays where it was
            return
        if abs(target - self.demand) > self.cfg.step_tolerance * self._p[(0x607F, 0)] * dt + 1:
            self._fault(ERR_STEP)
            return
        self.demand = float(target)

    def _supervise(self, dt: float) -> None:
        if self.sm.enabled and abs(self.following_error) > self._p[(0x6065, 0)]:
            self.fe_time += dt
            if self.fe_time * 1000 > self._p[(0x6066, 0)]:
                self._fault(ERR_FOLLOWING)
        else:
            self.fe_time = 0.0

    # ----- state machine and faults -----------------------------------------------------------------

    def _controlword(self, cw: int) -> None:
        before = self.sm.state
        self.controlword = cw
        after = self.sm.command(cw)
        if before is State.FAULT and after is not State.FAULT:
            self._clear_fault()
        if after is State.OPERATION_ENABLED and before is not after:
            self._enable()
        if self.mode == MODE_PP and after is State.OPERATION_ENABLED:
            self._pp_setpoint(cw)

    def _enable(self) -> None:
        """Entering operation enabled: the loop starts from where the axis is."""
        self.demand = float(self.motor.counts)
        self.profile.reset(self.demand)
        self.enabled_at = time.monotonic()
        self.fe_time = 0.0
        self._reset_extrapolation()

    def _pp_setpoint(self, cw: int) -> None:
        """Profile position: bit 4 new set-point (rising edge), bit 6 relative; ack on bit 12."""
        new = bool(cw & 0x10)
        if new and not self.setpoint_ack:
            target = self.target + (round(self.profile.target) if cw & 0x40 else 0)
            low, high = self._p[(0x607D, 1)], self._p[(0x607D, 2)]
            if not low <= target <= high:
                self._fault(ERR_SOFT_LIMIT)
                return
            self.profile.target = float(target)
            self.target_reached = False
        self.setpoint_ack = new

    def _target(self, value: int) -> None:
        self.target = value
        self.target_fresh = True

    def _set_mode(self, mode: int) -> None:
        self.mode = mode
        self.profile.reset(float(self.motor.counts))
        self.demand = float(self.motor.counts)
        self.setpoint_ack = False

    def _fault(self, code: int) -> None:
        """Raise a fault: 0x603F, 0x1001, 0x1003 history, EMCY, and the fault reaction."""
        if self.sm.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            return
        self.error_code = code
        self.error_register = _REGISTER.get(code, _MOTION_REGISTER if code >> 12 == 8 else 0x01)
        self.errors.insert(0, code)
        del self.errors[8:]
        self.sm.fault()
        if self.sm.state is State.FAULT_REACTION_ACTIVE and self.motor.stopped:
            self.sm.tick(True)
        self._emcy(code, self.error_register)
        if self.on_fault is not None:
            self.on_fault(self, code)

    def _clear_fault(self) -> None:
        self.error_code = 0
        self.error_register = 0
        self.fe_time = 0.0
        self._emcy(0x0000, 0)  # CiA 301: EMCY "error reset / no error"

    def _emcy(self, code: int, register: int) -> None:
        if self.node.nmt.state != "STOPPED" and not self.silenced:
            self.node.emcy.send(code, register)

    # ----- fault injection (0x2000) -----------------------------------------------------------------

    def _inject(self, sub: int, value: int) -> None:
        if sub == 1:
            self.silence(bool(value))
        elif sub == 2:
            self.tpdo_delay_s = value / 1000.0
        elif sub == 3:
            self.tpdo_drop = value
        elif sub == 4 and value:
            self._fault(value)

    def silence(self, on: bool) -> None:
        """Silence the node (no heartbeat, no PDOs, no EMCY; it still answers SDO) or bring it back."""
        with self.lock:
            self.silenced = on
            if on:
                self.node.nmt.stop_heartbeat()
            else:
                self.node.nmt.start_heartbeat(self._p[(0x1017, 0)])

    def write(self, index: int, subindex: int, value: int) -> None:
        """Write a dictionary value as the SDO server would (the runtime control uses this)."""
        obj = self.od[index]
        var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[subindex]
        with self.lock:
            self.node.set_data(index, subindex, var.encode_raw(value), check_writable=True)


def heartbeat_consumer_cob(entry: int) -> int | None:
    """COB-ID watched for a 0x1016 entry (node id in bits 16-23, time in ms in bits 0-15)."""
    node = (entry >> 16) & 0x7F
    return 0x700 + node if node and entry & 0xFFFF else None
