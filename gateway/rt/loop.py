"""The real-time loop: one CSP cycle, top to bottom, every cycle_ms.

    commands -> next planned sample -> correction swap -> limit check -> RPDOs -> read -> SYNC
    -> feedback -> supervision -> snapshot

- commands: start, move, pause, resume, abort, fault reset and replans are queued by other threads
  (`submit`) and applied here at the cycle's start, so the cycle shares no lock with them; a caller
  waits for its command's result. Planning never happens in the cycle.
- next planned sample: the playing plan's next sample (job or move) at the playback rate, or the
  held position; an axis whose drive is not enabled is streamed its own actual position, so it
  enables without a jump and a faulted drive is never pulled.
- correction: `gateway.trajectory.replan` output (made by the correction worker) is swapped in at a
  cycle boundary, at the sample it was made from; the active correction is recorded every cycle.
- limit check: every axis value is finite and within [min, max], and the plan's sample
  gateway.limit_margin_cycles ahead is too; a bad target never reaches a drive.
- RPDOs, then read (gateway.read_us before the SYNC the loop thread dispatches what the bus
  received: while the loop runs no receive thread competes with it, Master.take_reception), then
  the SYNC: sent here at the absolute deadline, or, with the kernel-timed SYNC, read back.
- feedback: positions and statuswords; following error against the target applied at the SYNC each
  TPDO answers (a SYNC that went out while the loop wrote nothing latched the target before it:
  gateway.rt.history). supervision: gateway.supervision; a fault ramps every axis to a stop along the path
  together, state FAULT with the cause. The scissor's sliders B1 and B2 are coupled: when one
  drive drops out (its own quick stop), the other follows it at the planned difference.
- snapshot: an immutable `Snapshot` of the cycle's outcome, which status readers take without a lock.

Late and lost cycles are safe by design. Each set-point names the SYNC it is for (the set-point
counter, gateway.master.layout), and a drive's demand at each SYNC is its newest set-point
extrapolated over its age at the velocity between its last two (drives.drive); past
gateway.setpoint_extrapolation_ms it holds. So a SYNC the loop wrote nothing for in time (late,
stalled, or a write straddling a kernel-timed SYNC: some drives got it before, the others after)
is bridged on the path, and the plan keeps to the SYNCs: the targets written for SYNC n are the
plan's sample n - lag, where lag counts only the SYNCs the drives held, beyond what they bridge
(`_plan_sync`), counted from the newest SYNC whose targets were all written before it: a late
write may reach some drives only with the next cycle's set-point, which supersedes it, so a drive
goes on from the older one (counted from the late write, a gap past the limit ended two steps
from where such a drive held, EMCY 0x8400). No drive sees a step beyond the plan's own, nor stops
and restarts after a gap it bridged. Without extrapolation (0 ms, drives that hold the last
target) the plan advances only after a cycle whose RPDOs were all written before a SYNC that
went out after them (the SYNC's kernel receive stamp later than the wall time the last RPDO send
returned); otherwise the next cycle sends the same targets again. `held` in the record marks a
cycle after bridged or held SYNCs, `sync` the SYNC each cycle's targets were for; a stall longer
than gateway.stall_limit_ms ends in the gateway's controlled stop.

Events (state changes, faults, job progress) leave the cycle through a queue to a writer thread:
no I/O in the cycle. `update()` is one deterministic cycle on whatever clock is passed in: the same
code runs on the wall clock in the daemon and on a `SteppedClock` in tests and simulated time.
"""

from __future__ import annotations

import gc
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from gateway.cia import NMT_OPERATIONAL, SYNC_COUNTER_OVERFLOW
from gateway.config import AXIS_NAMES, CellConfig
from gateway.errors import CellgateError
from gateway.kinematics import PosePlatform
from gateway.master import Master, drive_state
from gateway.record import RunRecord
from gateway.states import STATES, LoopState
from gateway.supervision import Fault, Supervisor
from gateway.trajectory import plan_joint_move

from .clock import Clock, MonotonicClock, set_realtime
from .history import SyncHistory
from .motion import Playback, stop_cycles
from .stats import CycleStats

log = logging.getLogger(__name__)
S = LoopState
_STATE_INDEX = {s: i for i, s in enumerate(STATES)}
_HIST = SYNC_COUNTER_OVERFLOW
"""SYNCs of targets and stamps kept: as far back as a TPDO's SYNC counter can name its SYNC."""
_SETTLE_S = 5.0
_STATUS_WINDOW = 2048
_COMMAND_TIMEOUT_S = 5.0
_ACTUAL_HISTORY = 1024
_B1, _B2 = AXIS_NAMES.index("B1"), AXIS_NAMES.index("B2")
RECORD_ONLY = frozenset({"vision_pose", "estimate"})
"""Events kept in the run record and logged at DEBUG only: every fused pose is two of them, which at
10 poses/s made the daemon's log (the journal) grow by 19 MB an hour."""


class _NoLink:
    actual = statusword = 0
    nmt_state = -1


_NO_LINK = _NoLink()


class CommandError(CellgateError, ValueError):
    """A command that does not apply in the current state; nothing was changed."""


@dataclass
class Job:
    """A job: its plans played one after the other (e.g. approach, then the path)."""

    name: str
    plans: list
    id: int = 0
    phase: int = 0
    state: str = "running"
    """running, pausing, paused, stopping, settling, completed, aborted, faulted."""
    paused_at: dict | None = None
    started: float = field(default_factory=time.time)
    ended: float | None = None
    playbacks: list = field(default_factory=list)
    """One Playback per plan, built before the job starts (never in the cycle)."""

    def as_dict(self, playback: Playback | None) -> dict:
        out = {
            "id": self.id,
            "name": self.name,
            "state": self.state,
            "phase": self.phase,
            "phases": len(self.plans),
            "paused_at": self.paused_at,
            "started": self.started,
            "ended": self.ended,
        }
        if playback is not None:
            out.update(index=playback.u, samples=playback.n, progress=playback.progress)
        return out


@dataclass(frozen=True)
class Snapshot:
    """One cycle's outcome, published by the loop for readers in other threads (never mutated)."""

    cycle: int
    t_s: float
    """Loop clock at the cycle's SYNC deadline, s since the loop started."""
    state: LoopState
    fault: Fault | None
    cmd: tuple[int, ...]
    actual: tuple[int, ...]
    actual_stamp: float
    """clock.stamp() of the SYNC at which the drives sampled `actual`."""
    ferr: tuple[float, ...]
    statusword: tuple[int, ...]
    nmt: tuple[int, ...]
    enabled: tuple[bool, ...]
    pose: tuple[float, ...]
    correction: tuple[float, ...]
    job: Job | None
    playback: Playback | None
    u: float
    rejoining: bool
    """A rejoin move back onto a paused path plays (no replan applies to it)."""
    held: bool


class _Command:
    """A queued command: run by the loop at a cycle's start; the caller waits for its outcome."""

    __slots__ = ("cancelled", "done", "error", "fn", "lock", "result")

    def __init__(self, fn: Callable[[], object]):
        self.fn = fn
        self.done = threading.Event()
        self.lock = threading.Lock()
        self.cancelled = False
        self.result = None
        self.error: BaseException | None = None

    def cancel(self) -> bool:
        """The caller gave up: never run it (False if it already ran)."""
        with self.lock:
            self.cancelled = not self.done.is_set()
            return self.cancelled

    def run(self) -> None:
        with self.lock:
            if self.cancelled:
                return
            self._run()

    def _run(self) -> None:
        try:
            self.result = self.fn()
        except BaseException as exc:  # handed to the waiting caller, never raised in the cycle
            self.error = exc
        self.done.set()


class RtLoop:
    """The gateway's cyclic CSP streaming for all axes (see the module docstring)."""

    def __init__(
        self,
        cfg: CellConfig,
        master: Master,
        clock: Clock | None = None,
        record: RunRecord | None = None,
        on_event: Callable[..., None] | None = None,
        feedback_wait_s: float = 0.01,
    ):
        self.cfg = cfg
        self.master = master
        self.clock = clock or MonotonicClock(int(cfg.gateway.spin_us * 1000))
        self.record = record
        self.on_event = on_event
        self.period_ns = round(cfg.cycle_ms * 1e6)
        self.read_ns = round(cfg.read_us * 1e3)
        self.stall_ns = round(cfg.gateway.stall_limit_ms * 1e6)
        self.cycle_s = cfg.cycle_s
        axes = [cfg.axes[n] for n in AXIS_NAMES]
        self.cpu = [a.counts_per_unit for a in axes]
        self.lower = [a.min for a in axes]
        self.upper = [a.max for a in axes]
        self.amax = [a.amax for a in axes]
        self._vmax_counts = [int(a.vmax * self.cycle_s * a.counts_per_unit) for a in axes]
        self.end_tol = [cfg.gateway.end_tolerance * a.following_error_window for a in axes]
        self.supervisor = Supervisor(cfg)
        self.stats = CycleStats()
        self.feedback_wait_s = feedback_wait_s
        self.platform = PosePlatform.from_config(cfg)
        # -- state owned by the loop thread (other threads read `snapshot`) -----------------------
        self.state = S.DISABLED
        self.fault: Fault | None = None
        self.job: Job | None = None
        self.last_job: Job | None = None
        """The newest job, kept for the status while moves follow it (a final alignment, a jog)."""
        self.playback: Playback | None = None
        self.pending: tuple | None = None
        """(new Playback, index in the old plan, old Playback, correction) waiting for its cycle."""
        self.hold_q: list[float] = [0.0] * 5
        self.enabled = [False] * 5
        self.override: list[float | None] = [None] * 5
        """Per-axis hold while a playback is paused: an axis re-enabled after a fault stays put."""
        self.rejoin_to: Playback | None = None
        self.actual_q = [0.0] * 5
        self.ferr = [0.0] * 5
        self.cmd = [0] * 5
        self.pose = [math.nan] * 5
        self.correction = [0.0] * 6
        self.cycle = 0
        self.t0_ns: int | None = None
        self.scheduling = ""
        self.bridge = cfg.extrapolation_cycles if master.layout.counted else 0
        """SYNCs a drive bridges without a set-point (0: it holds the last; gateway.master.layout)."""
        self._target_sync = 0
        """The SYNC number the last RPDOs were written for."""
        self._plan_sync: int | None = None
        """The SYNC number the plan's last sample streamed stands for: the SYNC it was written for,
        less the SYNCs the drives held (beyond what they bridge) while the loop wrote nothing."""
        self._latched = (0, 0)
        """(SYNC number, lag) of the newest targets written before their SYNC: what the drives latched."""
        self.applied = SyncHistory(_HIST, [0] * 5, self.bridge)
        """The targets each SYNC latched (gateway.rt.history): what a TPDO's following error is against."""
        self.actual_history: list[tuple] = [(-math.inf, (0,) * 5)] * _ACTUAL_HISTORY
        """(stamp of a SYNC, actual counts its TPDOs reported), a ring the loop writes once a cycle."""
        self._sync_stamps = [-math.inf] * _HIST
        """stamp() of the SYNCs just sent, by SYNC number: when the TPDOs answering them sampled."""
        self._stamped = 0
        """The newest SYNC number in _sync_stamps."""
        self.actual_stamp = -math.inf
        self._commands: deque[_Command] = deque()
        self._thread_id: int | None = None
        self._stop = threading.Event()
        self._last_sync_ns: int | None = None
        self._settle_cycles = 0
        self._stop_recorded = False
        self.snapshot_now: Snapshot = self._snapshot(0, False)
        self._events: deque[tuple] = deque()
        self._events_wake = threading.Event()
        self._events_stop = False
        self._events_flushing = threading.Lock()
        self._writer = threading.Thread(target=self._write_events, name="loop-events", daemon=True)
        self._writer.start()

    # -- events: queued in the cycle, written by a thread -----------------------------------------
    def event(self, kind: str, **fields) -> None:
        """An event for the run record, the log and the listener; any thread, no I/O here."""
        self._events.append((kind, time.monotonic(), time.time(), fields))
        if kind in ("state", "fault"):
            self._events_wake.set()

    def _write_events(self) -> None:
        while True:
            self._events_wake.wait(0.05)
            self._events_wake.clear()
            self.flush_events()
            if self._events_stop:
                return

    def flush_events(self) -> None:
        """Write out the queued events (the writer thread does it every 50 ms). One flush at a time:
        two would take events in turn and could hand them on out of order."""
        with self._events_flushing:
            while self._events:
                kind, t, wall, fields = self._events.popleft()
                if self.record is not None:
                    self.record.event(kind, t=t, wall=wall, **fields)
                level = logging.DEBUG if kind in RECORD_ONLY else logging.INFO
                log.log(level, kind, extra={"fields": fields})
                if self.on_event is not None:
                    self.on_event(kind, **fields)

    def close(self) -> None:
        """Stop the event writer after writing what is queued."""
        self._events_stop = True
        self._events_wake.set()
        self._writer.join(timeout=2.0)
        self.flush_events()

    def _set_state(self, state: LoopState, **why) -> None:
        if state != self.state:
            old, self.state = self.state, state
            self.event("state", old=old, new=state, **why)

    # -- running -------------------------------------------------------------------------------
    def run(self, cycles: int | None = None, realtime: bool = True) -> None:
        """Run cycles at absolute deadlines until stop() (or `cycles` cycles)."""
        if realtime:
            self.scheduling = set_realtime(self.cfg.gateway.rt_priority)
            self.event("loop_start", scheduling=self.scheduling, cycle_ms=self.cfg.cycle_ms)
        gc.collect()
        gc.freeze()  # everything alive now is never scanned again
        gc_was = gc.isenabled()
        gc.disable()
        self.master.take_reception()
        self._thread_id = threading.get_ident()
        try:
            clock = self.clock
            deadline = clock.now_ns() + self.period_ns
            if self.t0_ns is None:
                self.t0_ns = deadline
            n = 0
            while not self._stop.is_set() and (cycles is None or n < cycles):
                deadline = self.update(deadline)
                n += 1
        finally:
            self._thread_id = None
            self._drain_commands()  # a command queued as the loop stopped still gets its answer
            self.master.give_reception()
            if gc_was:
                gc.enable()
            gc.unfreeze()

    def stop(self) -> None:
        self._stop.set()

    @property
    def running(self) -> bool:
        return self._thread_id is not None

    @property
    def commands_waiting(self) -> int:
        """Commands submitted and not yet taken (they run at the next cycle's start)."""
        return len(self._commands)

    def submit(self, fn: Callable[[], object], timeout_s: float = _COMMAND_TIMEOUT_S):
        """Run `fn` in the loop thread at the next cycle's start and return its result (or raise its
        error). Without a running loop, or from the loop thread itself, `fn` runs at once."""
        if self._thread_id is None or self._thread_id == threading.get_ident():
            return fn()
        command = _Command(fn)
        self._commands.append(command)
        if self._thread_id is None:  # the loop stopped meanwhile: nobody else will run it
            self._drain_commands()
        if not command.done.wait(timeout_s) and command.cancel():
            raise TimeoutError(f"the real-time loop did not take the command within {timeout_s:g} s")
        if command.error is not None:
            raise command.error
        return command.result

    def _drain_commands(self) -> None:
        commands = self._commands
        while commands:
            commands.popleft().run()

    def update(self, deadline: int) -> int:
        """One cycle whose SYNC is due at `deadline` (ns); returns the next cycle's deadline."""
        clock, master = self.clock, self.master
        start = clock.now_ns()
        links = master.links
        self._drain_commands()
        # 1. next planned sample (job, move or hold) ------------------------------------------------
        dropped = None
        for i, link in enumerate(links):
            # a node out of NMT OPERATIONAL (or being reconfigured) takes no RPDO: it is streamed its
            # own position, like a disabled one (supervision names the cause), never coupled to its
            # partner slider, so it never comes back to a jump
            live = link.active and link.nmt_state == NMT_OPERATIONAL
            on = link.state == "OPERATION ENABLED" and live
            if (
                self.enabled[i]
                and not on
                and live
                and self.state not in (S.DISABLED, S.ENABLING, S.FAULT, S.DISABLING)
            ):
                dropped = Fault(
                    "drive_fault", link.axis, f"{link.label} left OPERATION ENABLED (now {link.state})"
                )
            if on and not self.enabled[i]:  # enable without a jump: hold where it is
                if self.playback is None:
                    self.hold_q[i] = link.actual / self.cpu[i]
                else:
                    self.override[i] = link.actual / self.cpu[i]
            self.enabled[i] = on
        if self.state in (S.DISABLED, S.ENABLING) and all(self.enabled):
            self._set_state(S.IDLE)
        # the plan's sample for the SYNC these targets are for (see the module docstring)
        target_sync = master.sync_count + 1
        if self._plan_sync is None:
            self._latched = (target_sync - 1, 0)
            self._plan_sync = target_sync - 1
        latched, lag = self._latched
        bridged = target_sync - latched - 1
        lag += max(0, bridged - self.bridge)
        steps = max(0, target_sync - lag - self._plan_sync)
        self._plan_sync += steps
        self._target_sync = target_sync
        held = bridged > 0
        if steps:
            pending = self.pending  # 2. correction: the replanned rest of the plan, at a cycle boundary
            if pending is not None and self._take_replan(*pending):
                self.pending = None
            pb = self.playback
            if pb is not None:
                q, self.pose = pb.advance(steps)
                ahead = pb.sample(pb.u + self.cfg.gateway.limit_margin_cycles * pb.step * pb.rate)[0]
            else:
                q = ahead = self.hold_q
            # 3. limit check: finite and inside every axis's travel, now and a few cycles ahead ----
            bad = self._limit_problem(q, ahead)
            cmd = self.cmd
            before = (cmd[_B1], cmd[_B2])
            for i in range(5):
                if not self.enabled[i]:
                    cmd[i] = links[i].actual
                elif bad is None:
                    held_axis = self.override[i]
                    cmd[i] = round((q[i] if held_axis is None else held_axis) * self.cpu[i])
                # else: keep the last good target on this axis; the fault below stops the rest
            if bad is None:
                self._couple_sliders(q, cmd, before)
            self._advance_job()
        else:  # the same targets again (see the module docstring); a disabled axis follows itself
            bad = None
            cmd = self.cmd
            for i in range(5):
                if not self.enabled[i]:
                    cmd[i] = links[i].actual
        # 4. RPDOs, before the SYNC ----------------------------------------------------------------
        synced = target_sync - 1
        self.applied.put(target_sync, list(cmd))
        master.write_targets(cmd)
        written = clock.now_ns()
        written_wall = time.time()
        # 5. read, 6. SYNC ------------------------------------------------------------------------
        clock.nap_until(deadline - self.read_ns)
        read_start = clock.now_ns()
        master.read()  # the previous SYNC's TPDOs, counted to it: the next SYNC is not sent yet
        reading = clock.now_ns() - read_start
        stall = None
        if master.kernel_sync:
            # from the kernel (socketcan BCM): the cycle follows the SYNC it reads back
            came = master.wait_sync(synced, 4 * self.period_ns / 1e9)
            if not came:
                self.stats.missed += 1
            # latched if that SYNC went out after the last RPDO was handed to the bus (its kernel
            # receive stamp later than the wall time the send returned); none yet: the next cycle
            # writes the same targets for it again
            late = not (came and master.last_sync_stamp > written_wall)
            if not late:
                self._latched = (target_sync, lag)
            # with bridging, also the SYNCs queued behind it (the loop late): the next targets are for
            # the SYNC after the newest one out. Stopping at the first left the loop a SYNC behind
            # for good on a loaded machine: every RPDO after its SYNC, every SYNC bridged
            if self.bridge:
                master.read()
            sent = master.last_sync_ns
            sync_stamp = master.last_sync_stamp
            deadline = (self._last_sync_ns or sent - self.period_ns) + self.period_ns
            self._last_sync_ns = sent
            gap = master.sync_count - synced - 1
            if gap > 0:
                self.stats.missed += gap
                if gap * self.period_ns > self.stall_ns:
                    stall = gap * self.period_ns
        else:  # produced here at the deadline, always after this cycle's RPDOs: always latched
            late = written > deadline
            self._latched = (target_sync, lag)
            clock.sleep_until(deadline)
            sent = clock.now_ns()  # the frame is handed to the bus now
            # the switch interval back before the SYNC's send: the send gives up the GIL, and
            # taking it back waits one interval, which at the spin's hold_s (5 ms) was a cycle and
            # more whenever another thread (a pose fused, a status encoded) wanted the GIL; threads
            # already waiting wait out the hold, so the send itself is not delayed
            clock.release()
            master.sync()
            sync_stamp = clock.stamp()
            if self._last_sync_ns is not None and sent - self._last_sync_ns - self.period_ns > self.stall_ns:
                stall = sent - self._last_sync_ns - self.period_ns
            self._last_sync_ns = sent
        count = master.sync_count
        # SYNCs read back in a backlog (the kernel's, while the loop was late) were sent a period apart
        for n in range(max(self._stamped + 1, count - _HIST + 1), count):
            self._sync_stamps[n % _HIST] = sync_stamp - (count - n) * self.cycle_s
        self._sync_stamps[count % _HIST] = sync_stamp
        self._stamped = count
        # 7. feedback --------------------------------------------------------------------------
        if clock.stepped:
            clock.synced()  # what answers the SYNC in simulated time runs now (SteppedClock.on_sync)
            master.wait_feedback(self.feedback_wait_s)
        for i, link in enumerate(links):
            self.actual_q[i] = link.actual / self.cpu[i]
            # a TPDO samples at its SYNC: the response to the previous SYNC's target
            applied = self.applied.get(link.feedback_sync - 1)[i]
            self.ferr[i] = (applied - link.actual) / self.cpu[i]
        # the positions read were sampled at the SYNC they answer (the previous one, or on a stepped
        # clock the one just sent)
        self.actual_stamp = self._sync_stamps[links[0].feedback_sync % _HIST]
        actual = tuple(link.actual for link in links)
        self.actual_history[self.cycle % _ACTUAL_HISTORY] = (self.actual_stamp, actual)
        # 8. supervision ---------------------------------------------------------------------------
        stats = self.stats
        if stall is not None:
            limit = self.cfg.gateway.stall_limit_ms
            stall = Fault(
                "stall", None, f"the loop stalled for {stall / 1e6:.1f} ms (stall_limit_ms {limit:g})"
            )
        fault = (
            bad
            or dropped
            or stall
            or self.supervisor.check(
                links,
                self.enabled,
                self.ferr,
                master.sync_count,
                stats.consecutive_overruns,
                not clock.stepped,
            )
        )
        if fault is not None:
            self.on_fault(fault)
        # statistics, record, next deadline ------------------------------------------------------
        end = clock.now_ns()
        nxt = deadline + self.period_ns
        if master.kernel_sync:
            end = min(end, nxt)  # the kernel keeps time: lateness shows as `late`, not as an overrun
        if late:
            stats.late += 1
        if held:
            stats.held += 1
        if end > nxt:
            stats.overruns += 1
            stats.consecutive_overruns += 1
            skipped = (end - nxt) // self.period_ns
            if skipped:
                stats.missed += skipped
                nxt += skipped * self.period_ns
        else:
            stats.consecutive_overruns = 0
        busy = written - start + reading + end - sent
        stats.record(sent - deadline, busy)
        self._record(deadline, sent - deadline, busy, held)
        self.cycle += 1
        self.snapshot_now = self._snapshot(deadline, held)
        return nxt

    def _couple_sliders(self, q, cmd: list[int], before: tuple[int, int]) -> None:
        """The scissor's two sliders B1 and B2 are one mechanism: when one drive is out (faulted,
        disabled, braking on its own ramp), the other follows its actual position at the plan's
        difference, so the platform's pitch stays the planned one while both come to rest. The
        follower's target moves at most vmax per cycle (the drive's own step limit)."""
        i, j = _B1, _B2
        if self.enabled[i] == self.enabled[j]:
            return
        out, follower = (i, j) if not self.enabled[i] else (j, i)
        planned = q[follower] - q[out]
        actual = self.master.links[out].actual / self.cpu[out]
        last = before[0 if follower == i else 1]
        step = self._vmax_counts[follower]
        wanted = round((actual + planned) * self.cpu[follower])
        cmd[follower] = last + max(-step, min(step, wanted - last))
        # once the partner is back the follower stays here (no jump back onto the plan): a resume
        # rejoins the path from where both are
        target = cmd[follower] / self.cpu[follower]
        if self.playback is not None:
            self.override[follower] = target
        else:
            self.hold_q[follower] = target

    def _snapshot(self, deadline: int, held: bool) -> Snapshot:
        links = self.master.links or [_NO_LINK] * 5  # before open(): five silent axes
        pb = self.playback
        return Snapshot(
            cycle=self.cycle,
            t_s=(deadline - (self.t0_ns or deadline)) / 1e9,
            state=self.state,
            fault=self.fault,
            cmd=tuple(self.cmd),
            actual=tuple(link.actual for link in links),
            actual_stamp=self.actual_stamp,
            ferr=tuple(self.ferr),
            statusword=tuple(link.statusword for link in links),
            nmt=tuple(link.nmt_state for link in links),
            enabled=tuple(self.enabled),
            pose=tuple(self.pose),
            correction=tuple(self.correction),
            job=self.job or self.last_job,
            playback=pb,
            u=pb.u if pb is not None else 0.0,
            rejoining=self.rejoin_to is not None,
            held=held,
        )

    def _take_replan(self, new: Playback, index: int, old: Playback, correction: list[float]) -> bool:
        """Swap in a replanned plan whose sample 0 is `old`'s sample `index`; True when done with it."""
        if (
            self.playback is not old
            or self.state != S.RUNNING
            or old.ramping
            or old.rate != 1.0
            or self.rejoin_to is not None
        ):
            return True  # the plan it was made from is gone or not streaming at full rate: drop it
        if old.u + old.step < index:
            return False  # not there yet: keep it for a later cycle
        new.u = old.u - index
        self.playback = new
        if self.job is not None:
            self.job.playbacks[self.job.phase] = new
        self.correction = correction
        return True

    def offer_replan(self, old: Playback, new_plan, index: int, correction: list[float]) -> bool:
        """Queue a replanned plan (made by a worker thread) for the cycle to swap in at `index`; a
        newer one supersedes one still waiting. False if the loop is already past `index`."""
        new = Playback(new_plan, self.cycle_s, name=old.name)

        def offer() -> bool:
            if self.playback is not old or old.u > index or self.rejoin_to is not None:
                return False
            self.pending = (new, index, old, correction)
            return True

        return self.submit(offer)

    def _limit_problem(self, q, ahead) -> Fault | None:
        for i in range(5):
            v = q[i]
            if not math.isfinite(v):
                return Fault("limit", AXIS_NAMES[i], f"target of {AXIS_NAMES[i]} is not finite; not sent")
            if not self.lower[i] <= v <= self.upper[i]:
                return Fault(
                    "limit",
                    AXIS_NAMES[i],
                    f"target {AXIS_NAMES[i]} = {v:.4f} is beyond "
                    f"[{self.lower[i]:g}, {self.upper[i]:g}]; not sent",
                )
            if not self.lower[i] <= ahead[i] <= self.upper[i]:
                return Fault(
                    "limit",
                    AXIS_NAMES[i],
                    f"{AXIS_NAMES[i]} would cross its limit [{self.lower[i]:g}, {self.upper[i]:g}] within "
                    f"{self.cfg.gateway.limit_margin_cycles} cycles (planned {ahead[i]:.4f})",
                )
        return None

    def _record(self, deadline: int, jitter: int, busy: int, held: bool) -> None:
        rec = self.record
        if rec is None:
            return
        row = rec.row()
        row["t_s"] = (deadline - (self.t0_ns or deadline)) / 1e9
        row["cycle"] = self.cycle
        row["state"] = _STATE_INDEX[self.state]
        row["job_index"] = self.playback.u if self.playback is not None else -1.0
        row["pose"] = self.pose
        row["correction"] = self.correction
        row["cmd"] = self.cmd
        row["actual"] = [link.actual for link in self.master.links]
        row["ferr"] = self.ferr
        row["jitter_us"] = jitter / 1000.0
        row["busy_us"] = busy / 1000.0
        row["held"] = held
        row["sync"] = self._target_sync
        rec.commit()

    # -- job progress (in the cycle) ----------------------------------------------------------------
    def _advance_job(self) -> None:
        pb, job = self.playback, self.job
        if pb is None:
            return
        state = self.state
        if state in (S.PAUSING, S.STOPPING, S.FAULT) and pb.stopped:
            self._stopped(pb, job)
        elif state in (S.RUNNING, S.MOVING) and pb.done:
            if self.rejoin_to is not None:  # back on the paused path: continue it
                self.playback, self.rejoin_to = self.rejoin_to, None
                self.playback.ramp_to(1.0, self._start_cycles())
                return
            if job is not None and job.phase + 1 < len(job.plans):
                job.phase += 1
                self.playback = job.playbacks[job.phase]
                self.event("job_phase", job=job.name, phase=job.phase)
                return
            final = pb.q[-1].tolist()
            if all(abs(a - f) <= t for a, f, t in zip(self.actual_q, final, self.end_tol)):
                self.hold_q = list(final)
                self.playback = None
                self.pending = None
                if job is not None:
                    job.state, job.ended = "completed", time.time()
                    self.event("job_end", job=job.name, result="completed", final_axes=self.actual_q[:])
                self._set_state(S.IDLE, reason=f"{pb.name} completed")
            else:
                if job is not None:
                    job.state = "settling"
                self._settle_cycles += 1
                if self._settle_cycles * self.cycle_s > _SETTLE_S:
                    off = [f"{n} {a - f:+.4f}" for n, a, f in zip(AXIS_NAMES, self.actual_q, final)]
                    self.on_fault(
                        Fault(
                            "following_error",
                            None,
                            f"{pb.name} did not settle at its end within {_SETTLE_S:g} s: {', '.join(off)}",
                        )
                    )

    def _stopped(self, pb: Playback, job: Job | None) -> None:
        q, _ = pb.sample(pb.u)
        where = {"index": pb.u, "phase": job.phase if job else 0, "axes": dict(zip(AXIS_NAMES, q))}
        if self.state == S.STOPPING or job is None:
            self.hold_q = [q[i] if h is None else h for i, h in enumerate(self.override)]
            self.playback = self.rejoin_to = self.pending = None
            self.override = [None] * 5
            if job is not None:
                job.state, job.ended, job.paused_at = "aborted", time.time(), where
                self.event("job_end", job=job.name, result="aborted", at=where)
            self._set_state(S.IDLE if self.state != S.FAULT else S.FAULT, reason="stopped")
            return
        if job is not None and not self._stop_recorded:
            self._stop_recorded = True
            job.state = "faulted" if self.state == S.FAULT else "paused"
            job.paused_at = where
            self.event(
                "job_paused", job=job.name, at=where, fault=self.fault.as_dict() if self.fault else None
            )
        if self.state == S.PAUSING:
            self._set_state(S.PAUSED)

    def _ramp_stop(self) -> None:
        """Every axis along the path to a stop, together: one playback rate for all five, so the
        coupled sliders B1 and B2 keep the plan's difference (the platform's pitch) all the way."""
        pb = self.playback
        self._stop_recorded = False
        self.pending = None
        if pb is not None and not pb.stopped:
            n = stop_cycles(pb.velocity(), self.amax, self.cycle_s, self.cfg.gateway.stop_time_s)
            pb.ramp_to(0.0, n)

    def on_fault(self, fault: Fault) -> None:
        """Controlled stop of all axes, state FAULT with the cause (first cause kept). Loop thread."""
        if self.state == S.FAULT:
            return
        self.fault = fault
        if self.job is not None and self.playback is not None:
            self.job.state = "faulted"
        self._ramp_stop()
        self._set_state(S.FAULT, cause=fault.as_dict())
        if self.playback is None:
            self.hold_q = [c / p for c, p in zip(self.cmd, self.cpu)]

    # -- commands (any thread; applied in the loop thread through submit) ----------------------------
    def current_q(self) -> list[float]:
        """Actual axis values of the last cycle."""
        snap = self.snapshot_now
        return [c / p for c, p in zip(snap.actual, self.cpu)]

    def commanded_q(self) -> list[float]:
        """The axis values the drives were last commanded: where a new move starts. From the actual
        values it starts a following error away from what the drives hold, a step (EMCY 0x8400
        when a move followed one still settling, in-process at 2 ms)."""
        snap = self.snapshot_now
        return [c / p for c, p in zip(snap.cmd, self.cpu)]

    def begin_enabling(self) -> None:
        self.submit(lambda: self._set_state(S.ENABLING))

    def begin_disabling(self, reason: str) -> None:
        """The drives are about to be disabled: leaving OPERATION ENABLED is no fault from now on."""
        self.submit(lambda: self._set_state(S.DISABLING, reason=reason))

    def start_job(self, job: Job) -> None:
        job.playbacks = [Playback(p, self.cycle_s, name=job.name) for p in job.plans]

        def start() -> None:
            self.require("start a job", S.IDLE)
            self.job = self.last_job = job
            self.playback = job.playbacks[0]
            self._settle_cycles = 0
            self._set_state(S.RUNNING, job=job.name)
            self.event("job_start", job=job.name, id=job.id, phases=len(job.plans))

        self.submit(start)

    def move(self, plan, name: str = "move") -> None:
        playback = Playback(plan, self.cycle_s, name=name)

        def move() -> None:
            self.require("move", S.IDLE)
            self.job = None
            self.playback = playback
            self._settle_cycles = 0
            self._set_state(S.MOVING, move=name)

        self.submit(move)

    def pause(self) -> None:
        def pause() -> None:
            self.require("pause", S.RUNNING, S.MOVING)
            self._ramp_stop()
            if self.job is not None:
                self.job.state = "pausing"
            self._set_state(S.PAUSING)

        self.submit(pause)

    def resume(self) -> None:
        """Continue a paused job or move; if an axis is off the paused point, first rejoin it."""

        def where() -> tuple:
            self.require("resume", S.PAUSED)
            if not all(self.enabled):
                off = [n for n, e in zip(AXIS_NAMES, self.enabled) if not e]
                raise CommandError(f"cannot resume: axes not enabled: {', '.join(off)}")
            path = self.rejoin_to or self.playback
            return path, path.sample(path.u)[0], list(self.actual_q)

        path, q_path, q_now = self.submit(where)
        rejoin = None
        # off the paused point by more than one cycle at vmax: going on from there would be a step
        # the drive refuses (EMCY 0x8400), whatever end_tol allows
        tol = [min(e, v) for e, v in zip(self.end_tol, self._vmax_per_cycle())]
        if any(abs(a - b) > t for a, b, t in zip(q_now, q_path, tol)):
            move = plan_joint_move(self.platform, q_now, q_path, self.cycle_s)  # planned outside the cycle
            rejoin = Playback(move, self.cycle_s, name="rejoin")

        def resume() -> None:
            self.require("resume", S.PAUSED)
            if (self.rejoin_to or self.playback) is not path:
                raise CommandError("cannot resume: the paused plan changed meanwhile")
            if rejoin is not None:
                self.rejoin_to, self.playback = path, rejoin
                self.event("rejoin", to_index=path.u, seconds=rejoin.n * self.cycle_s)
            else:
                self.rejoin_to, self.playback = None, path
                path.ramp_to(1.0, self._start_cycles())
            self.override = [None] * 5
            if self.job is not None:
                self.job.state = "running"
            self._set_state(S.RUNNING if self.job is not None else S.MOVING)

        self.submit(resume)

    def _start_cycles(self) -> int:
        return stop_cycles(self._vmax_per_cycle(), self.amax, self.cycle_s, self.cfg.gateway.stop_time_s)

    def abort(self) -> None:
        def abort() -> None:
            self.require("abort", S.RUNNING, S.MOVING, S.PAUSING, S.PAUSED)
            if self.state == S.PAUSED:
                self._set_state(S.STOPPING)
                self._stopped(self.playback, self.job)
                return
            self._ramp_stop()
            self._set_state(S.STOPPING)

        self.submit(abort)

    def clear_fault(self) -> None:
        """After the daemon reset the drives: FAULT -> PAUSED (job paused) or IDLE."""

        def clear() -> None:
            self.require("reset", S.FAULT)
            if not all(self.enabled):
                off = [n for n, e in zip(AXIS_NAMES, self.enabled) if not e]
                raise CommandError(f"cannot clear the fault: axes not enabled: {', '.join(off)}")
            pb = self.playback
            if pb is not None and not pb.stopped:
                raise CommandError("cannot clear the fault while the stop ramp is still running")
            self.fault = None
            for link in self.master.links:
                link.emergencies.clear()
            if pb is not None:
                if self.job is not None:
                    self.job.state = "paused"
                self._set_state(S.PAUSED, reason="fault reset")
            else:
                self.hold_q = list(self.actual_q)
                self._set_state(S.IDLE, reason="fault reset")

        self.submit(clear)

    def _vmax_per_cycle(self) -> list[float]:
        return [self.cfg.axes[n].vmax * self.cycle_s for n in AXIS_NAMES]

    def require(self, what: str, *states: LoopState) -> None:
        """CommandError unless the loop is in one of `states` (checked again where it is applied)."""
        state = self.state
        if state not in states:
            fault = self.fault
            cause = f" ({fault.message})" if fault else ""
            raise CommandError(f"cannot {what} in state {state}{cause}; needs {' or '.join(states)}")

    def actual_at(self, stamp: float) -> list[float] | None:
        """Actual axis values at `stamp` (the clock's stamp(): epoch or simulated seconds),
        interpolated between the SYNCs around it; None if it is not in the last ~1000 cycles."""
        n = self.cycle
        ring = self.actual_history
        later = None
        for k in range(n - 1, max(n - _ACTUAL_HISTORY, 0) - 1, -1):
            t, counts = ring[k % _ACTUAL_HISTORY]
            if t <= stamp:
                if later is None:
                    return [c / p for c, p in zip(counts, self.cpu)] if stamp - t < 2 * self.cycle_s else None
                t1, c1 = later
                w = (stamp - t) / (t1 - t) if t1 > t else 0.0
                return [(a + w * (b - a)) / p for a, b, p in zip(counts, c1, self.cpu)]
            later = (t, counts)
        return None

    # -- status (any thread, from the published snapshot) --------------------------------------------
    def snapshot(self) -> dict:
        """State, axes, job, cycle statistics (for the status message)."""
        snap = self.snapshot_now
        axes = {}
        for i, (name, link) in enumerate(zip(AXIS_NAMES, self.master.links)):
            axes[name] = {
                "node_id": link.node_id,
                "actual": snap.actual[i] / self.cpu[i],
                "target": snap.cmd[i] / self.cpu[i],
                "actual_counts": snap.actual[i],
                "target_counts": snap.cmd[i],
                "following_error": snap.ferr[i],
                "drive_state": drive_state(snap.statusword[i]),
                "statusword": snap.statusword[i],
                "nmt": snap.nmt[i],
                "enabled": snap.enabled[i],
            }
        return {
            "state": snap.state,
            "fault": snap.fault.as_dict() if snap.fault else None,
            "axes": axes,
            "actual_stamp": snap.actual_stamp if math.isfinite(snap.actual_stamp) else None,
            # a move after the job (the final alignment) is not the job's progress
            "job": snap.job.as_dict(snap.playback if snap.job is self.job else None) if snap.job else None,
            "pose": [v if math.isfinite(v) else None for v in snap.pose],
            "correction": list(snap.correction),
            "cycle": {
                "count": snap.cycle,
                "period_ms": self.cfg.cycle_ms,
                **self.stats.summary(_STATUS_WINDOW),
            },
        }
