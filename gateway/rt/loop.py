"""The real-time loop: one CSP cycle, top to bottom, every cycle_ms.

    next planned sample -> correction -> limit check -> RPDOs -> read -> (deadline) SYNC -> feedback
    -> supervision

- next planned sample: the playing plan's next sample (job or move) at the playback rate, or the
  held position; an axis whose drive is not enabled is streamed its own actual position, so it
  enables without a jump and a faulted drive is never pulled.
- correction: vision corrections are folded into the plan by `gateway.trajectory.replan` in a worker
  thread; the new plan is swapped in here, at a cycle boundary, and the active correction transform
  is recorded with every cycle.
- limit check: every axis value is finite and within [min, max], and the plan's sample
  gateway.limit_margin_cycles ahead is too (a limit about to be crossed); a bad target never
  reaches a drive.
- RPDOs are written right after the previous SYNC, a whole cycle ahead of their own.
- read: gateway.read_us (default half a cycle) before the SYNC the loop thread dispatches what the
  bus received (the previous SYNC's TPDOs, heartbeats, EMCY, SDO replies): while the loop runs no
  receive thread competes with it for the GIL (Master.take_reception).
- the SYNC is sent at the absolute deadline (time.monotonic_ns; sleep to spin_us before it, then
  spin).
- feedback: positions and statuswords as read; following error against the target that was
  applied at the SYNC each TPDO answers.
- supervision: see gateway.supervision; a fault starts a controlled stop of all axes along the
  path (a playback-rate ramp), state FAULT with the cause, the job paused at a recorded index.

Commands (start, pause, resume, abort, move) come from other threads and take the loop's lock
briefly; planning never happens under it. Nothing in the cycle does SDO, I/O or large allocation.
"""

from __future__ import annotations

import gc
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from gateway.config import AXIS_NAMES, CellConfig
from gateway.errors import CellgateError
from gateway.kinematics import PosePlatform
from gateway.master import Master
from gateway.record import STATES, RunRecord
from gateway.supervision import Fault, Supervisor
from gateway.trajectory import plan_joint_move

from .clock import Clock, MonotonicClock, set_realtime
from .motion import Playback, stop_cycles
from .stats import CycleStats

log = logging.getLogger(__name__)
_STATE_INDEX = {s: i for i, s in enumerate(STATES)}
_HIST = 8
_SETTLE_S = 5.0
_STATUS_WINDOW = 2048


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
        self.cycle_s = cfg.cycle_s
        axes = [cfg.axes[n] for n in AXIS_NAMES]
        self.cpu = [a.counts_per_unit for a in axes]
        self.lower = [a.min for a in axes]
        self.upper = [a.max for a in axes]
        self.amax = [a.amax for a in axes]
        self.end_tol = [cfg.gateway.end_tolerance * a.following_error_window for a in axes]
        self.supervisor = Supervisor(cfg)
        self.stats = CycleStats()
        self.feedback_wait_s = feedback_wait_s
        self.lock = threading.RLock()
        self.state = "DISABLED"
        self.fault: Fault | None = None
        self.job: Job | None = None
        self.playback: Playback | None = None
        self.pending: tuple | None = None
        """(new Playback, index in the old plan, old Playback, correction) waiting for its cycle."""
        self.hold_q: list[float] = [0.0] * 5
        self.enabled = [False] * 5
        self.override: list[float | None] = [None] * 5
        """Per-axis hold while a playback is paused: an axis re-enabled after a fault stays put."""
        self._rejoin_to: Playback | None = None
        self.platform = PosePlatform.from_config(cfg)
        self.actual_q = [0.0] * 5
        self.ferr = [0.0] * 5
        self.cmd = [0] * 5
        self.pose = [math.nan] * 5
        self.correction = [0.0] * 6
        self._hist = [[0] * 5 for _ in range(_HIST)]
        self.cycle = 0
        self.t0_ns: int | None = None
        self.scheduling = ""
        self._stop = threading.Event()
        self._last_sync_ns: int | None = None
        self._sync_lost = False
        self._settle_cycles = 0
        self._stop_recorded = False

    # -- events --------------------------------------------------------------------------------
    def event(self, kind: str, **fields) -> None:
        """An event: to the run record, the log and the daemon's listener (never from hot code)."""
        if self.record is not None:
            self.record.event(kind, **fields)
        log.info(kind, extra={"fields": fields})
        if self.on_event is not None:
            self.on_event(kind, **fields)

    def _set_state(self, state: str, **why) -> None:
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
        try:
            clock = self.clock
            deadline = clock.now_ns() + self.period_ns
            if self.t0_ns is None:
                self.t0_ns = deadline
            n = 0
            while not self._stop.is_set() and (cycles is None or n < cycles):
                deadline = self.run_cycle(deadline)
                n += 1
        finally:
            self.master.give_reception()
            if gc_was:
                gc.enable()
            gc.unfreeze()

    def stop(self) -> None:
        self._stop.set()

    def run_cycle(self, deadline: int) -> int:
        """One cycle whose SYNC is due at `deadline` (ns); returns the next cycle's deadline."""
        clock, master = self.clock, self.master
        start = clock.now_ns()
        links = master.links
        with self.lock:
            # 1. next planned sample (job, move or hold) ----------------------------------------
            dropped = None
            for i, link in enumerate(links):
                on = link.state == "OPERATION ENABLED"
                if (
                    self.enabled[i]
                    and not on
                    and self.state not in ("DISABLED", "ENABLING", "FAULT", "DISABLING")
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
            if self.state in ("DISABLED", "ENABLING") and all(self.enabled):
                self._set_state("IDLE")
            pending = self.pending  # 2. correction: the replanned rest of the plan, at a cycle boundary
            if pending is not None and self._take_replan(*pending):
                self.pending = None
            pb = self.playback
            if pb is not None:
                q, self.pose = pb.advance()
                ahead = pb.sample(pb.u + self.cfg.gateway.limit_margin_cycles * pb.step * pb.rate)[0]
            else:
                q = ahead = self.hold_q
            # 3. limit check: finite and inside every axis's travel, now and a few cycles ahead --
            bad = self._limit_problem(q, ahead)
            cmd = self.cmd
            for i in range(5):
                if not self.enabled[i]:
                    cmd[i] = links[i].actual
                elif bad is None:
                    held = self.override[i]
                    cmd[i] = round((q[i] if held is None else held) * self.cpu[i])
                # else: keep the last good target on this axis; the fault below stops the rest
            self._advance_job()
        # 4. RPDOs, before the SYNC ----------------------------------------------------------------
        synced = master.sync_count
        self._hist[(master.sync_count + 1) % _HIST] = list(cmd)
        if not self._sync_lost:  # after a lost kernel SYNC: no second target before the next SYNC
            master.write_targets(cmd)
        written = clock.now_ns()
        # late: a kernel SYNC already passed, or the loop's own deadline did
        late = master.sync_count != synced if master.kernel_sync else written > deadline
        # 5. read, 6. SYNC ------------------------------------------------------------------------
        clock.nap_until(deadline - self.read_ns)
        read_start = clock.now_ns()
        master.read()  # the previous SYNC's TPDOs, counted to it: the next SYNC is not sent yet
        reading = clock.now_ns() - read_start
        if master.kernel_sync:
            # from the kernel (socketcan BCM): the cycle follows the SYNC it reads back
            self._sync_lost = not master.wait_sync(synced, 4 * self.period_ns / 1e9)
            if self._sync_lost:
                self.stats.missed += 1
            sent = master.last_sync_ns
            deadline = (self._last_sync_ns or sent - self.period_ns) + self.period_ns
            self._last_sync_ns = sent
            gap = master.sync_count - synced - 1
            if gap > 0:
                self.stats.missed += gap
        else:  # produced here at the deadline
            clock.sleep_until(deadline)
            sent = clock.now_ns()  # the frame is handed to the bus now
            master.sync()
            clock.release()
        # 7. feedback --------------------------------------------------------------------------
        if clock.stepped:
            master.wait_feedback(self.feedback_wait_s)
        for i, link in enumerate(links):
            self.actual_q[i] = link.actual / self.cpu[i]
            # a TPDO samples at its SYNC: the response to the previous SYNC's target
            applied = self._hist[(link.feedback_sync - 1) % _HIST][i]
            self.ferr[i] = (applied - link.actual) / self.cpu[i]
        # 8. supervision ---------------------------------------------------------------------------
        stats = self.stats
        fault = (
            bad
            or dropped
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
        self._record(deadline, sent - deadline, busy)
        self.cycle += 1
        return nxt

    def _take_replan(self, new: Playback, index: int, old: Playback, correction: list[float]) -> bool:
        """Swap in a replanned plan whose sample 0 is `old`'s sample `index`; True when done with it."""
        if self.playback is not old or self.state != "RUNNING" or old.ramping or old.rate != 1.0:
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
        """Queue a replanned plan (made by a worker thread) for the cycle to swap in at `index`."""
        new = Playback(new_plan, self.cycle_s, name=old.name)
        with self.lock:
            if self.playback is not old or old.u > index:
                return False
            self.pending = (new, index, old, correction)
            return True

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

    def _record(self, deadline: int, jitter: int, busy: int) -> None:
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
        rec.commit()

    # -- job progress (under the lock, once per cycle) --------------------------------------------
    def _advance_job(self) -> None:
        pb, job = self.playback, self.job
        if pb is None:
            return
        state = self.state
        if state in ("PAUSING", "STOPPING", "FAULT") and pb.stopped:
            self._stopped(pb, job)
        elif state in ("RUNNING", "MOVING") and pb.done:
            if self._rejoin_to is not None:  # back on the paused path: continue it
                self.playback, self._rejoin_to = self._rejoin_to, None
                self.playback.ramp_to(1.0, self._start_cycles())
                return
            if job is not None and job.phase + 1 < len(job.plans):
                job.phase += 1
                self.playback = job.playbacks[job.phase]
                self.event("job_phase", job=job.name, phase=job.phase)
                return
            final = pb.q[-1]
            if all(abs(a - f) <= t for a, f, t in zip(self.actual_q, final, self.end_tol)):
                self.hold_q = list(final)
                self.playback = None
                if job is not None:
                    job.state, job.ended = "completed", time.time()
                    self.event("job_end", job=job.name, result="completed", final_axes=self.actual_q[:])
                self._set_state("IDLE", reason=f"{pb.name} completed")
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
        if self.state == "STOPPING" or job is None:
            self.hold_q = [q[i] if h is None else h for i, h in enumerate(self.override)]
            self.playback = self._rejoin_to = None
            self.override = [None] * 5
            if job is not None:
                job.state, job.ended, job.paused_at = "aborted", time.time(), where
                self.event("job_end", job=job.name, result="aborted", at=where)
            self._set_state("IDLE" if self.state != "FAULT" else "FAULT", reason="stopped")
            return
        if job is not None and not self._stop_recorded:
            self._stop_recorded = True
            job.state = "faulted" if self.state == "FAULT" else "paused"
            job.paused_at = where
            self.event(
                "job_paused", job=job.name, at=where, fault=self.fault.as_dict() if self.fault else None
            )
        if self.state == "PAUSING":
            self._set_state("PAUSED")

    def _ramp_stop(self) -> None:
        pb = self.playback
        self._stop_recorded = False
        if pb is not None and not pb.stopped:
            n = stop_cycles(pb.velocity(), self.amax, self.cycle_s, self.cfg.gateway.stop_time_s)
            pb.ramp_to(0.0, n)

    def on_fault(self, fault: Fault) -> None:
        """Controlled stop of all axes, state FAULT with the cause (first cause kept)."""
        with self.lock:
            if self.state == "FAULT":
                return
            self.fault = fault
            if self.job is not None and self.playback is not None:
                self.job.state = "faulted"
            self._ramp_stop()
            self._set_state("FAULT", cause=fault.as_dict())
            if self.playback is None:
                self.hold_q = [c / p for c, p in zip(self.cmd, self.cpu)]

    # -- commands (any thread) ---------------------------------------------------------------------
    def current_q(self) -> list[float]:
        with self.lock:
            return list(self.actual_q)

    def start_job(self, job: Job) -> None:
        job.playbacks = [Playback(p, self.cycle_s, name=job.name) for p in job.plans]
        with self.lock:
            self._require("start a job", "IDLE")
            self.job = job
            self.playback = job.playbacks[0]
            self._settle_cycles = 0
            self._set_state("RUNNING", job=job.name)
            self.event("job_start", job=job.name, phases=len(job.plans))

    def move(self, plan, name: str = "move") -> None:
        playback = Playback(plan, self.cycle_s, name=name)
        with self.lock:
            self._require("move", "IDLE")
            self.job = None
            self.playback = playback
            self._set_state("MOVING", move=name)

    def pause(self) -> None:
        with self.lock:
            self._require("pause", "RUNNING", "MOVING")
            self._ramp_stop()
            if self.job is not None:
                self.job.state = "pausing"
            self._set_state("PAUSING")

    def resume(self) -> None:
        """Continue a paused job or move; if an axis is off the paused point, first rejoin it."""
        with self.lock:
            self._require("resume", "PAUSED")
            if not all(self.enabled):
                off = [n for n, e in zip(AXIS_NAMES, self.enabled) if not e]
                raise CommandError(f"cannot resume: axes not enabled: {', '.join(off)}")
            path = self._rejoin_to or self.playback
            q_path, _ = path.sample(path.u)
            q_now = list(self.actual_q)
        rejoin = None
        if any(abs(a - b) > t for a, b, t in zip(q_now, q_path, self.end_tol)):
            move = plan_joint_move(self.platform, q_now, q_path, self.cycle_s)  # planned outside the lock
            rejoin = Playback(move, self.cycle_s, name="rejoin")
        with self.lock:
            self._require("resume", "PAUSED")
            if rejoin is not None:
                self._rejoin_to, self.playback = path, rejoin
                self.event("rejoin", to_index=path.u, seconds=rejoin.n * self.cycle_s)
            else:
                self._rejoin_to, self.playback = None, path
                path.ramp_to(1.0, self._start_cycles())
            self.override = [None] * 5
            if self.job is not None:
                self.job.state = "running"
            self._set_state("RUNNING" if self.job is not None else "MOVING")

    def _start_cycles(self) -> int:
        return stop_cycles(self._vmax_per_cycle(), self.amax, self.cycle_s, self.cfg.gateway.stop_time_s)

    def abort(self) -> None:
        with self.lock:
            self._require("abort", "RUNNING", "MOVING", "PAUSING", "PAUSED")
            if self.state == "PAUSED":
                self._set_state("STOPPING")
                self._stopped(self.playback, self.job)
                return
            self._ramp_stop()
            self._set_state("STOPPING")

    def clear_fault(self) -> None:
        """After the daemon reset the drives: FAULT -> PAUSED (job paused) or IDLE."""
        with self.lock:
            self._require("reset", "FAULT")
            if not all(self.enabled):
                off = [n for n, e in zip(AXIS_NAMES, self.enabled) if not e]
                raise CommandError(f"cannot clear the fault: axes not enabled: {', '.join(off)}")
            self.fault = None
            for link in self.master.links:
                link.emergencies.clear()
            pb = self.playback
            if pb is not None:
                if not pb.stopped:
                    raise CommandError("cannot clear the fault while the stop ramp is still running")
                if self.job is not None:
                    self.job.state = "paused"
                self._set_state("PAUSED", reason="fault reset")
            else:
                self.hold_q = list(self.actual_q)
                self._set_state("IDLE", reason="fault reset")

    def _vmax_per_cycle(self) -> list[float]:
        return [self.cfg.axes[n].vmax * self.cycle_s for n in AXIS_NAMES]

    def _require(self, what: str, *states: str) -> None:
        if self.state not in states:
            cause = f" ({self.fault.message})" if self.fault else ""
            raise CommandError(f"cannot {what} in state {self.state}{cause}; needs {' or '.join(states)}")

    # -- status ------------------------------------------------------------------------------
    def snapshot(self) -> dict:
        """State, axes, job, cycle statistics (for the status message)."""
        with self.lock:
            axes = {}
            for i, (name, link) in enumerate(zip(AXIS_NAMES, self.master.links)):
                axes[name] = {
                    "node_id": link.node_id,
                    "actual": self.actual_q[i],
                    "target": self.cmd[i] / self.cpu[i],
                    "actual_counts": link.actual,
                    "target_counts": self.cmd[i],
                    "following_error": self.ferr[i],
                    "drive_state": link.state,
                    "statusword": link.statusword,
                    "nmt": link.nmt_state,
                    "enabled": self.enabled[i],
                }
            job = self.job.as_dict(self.playback) if self.job is not None else None
            out = {
                "state": self.state,
                "fault": self.fault.as_dict() if self.fault else None,
                "axes": axes,
                "job": job,
                "pose": [v if math.isfinite(v) else None for v in self.pose],
                "correction": list(self.correction),
            }
        # outside the lock: the loop must never wait for statistics
        out["cycle"] = {
            "count": self.cycle,
            "period_ms": self.cfg.cycle_ms,
            **self.stats.summary(_STATUS_WINDOW),
        }
        return out
