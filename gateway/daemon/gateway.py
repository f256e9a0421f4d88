"""The gateway: master + real-time loop + run record, with a lifecycle and validated commands.

Lifecycle (ros2_control style): `configure()` checks the bus budget, boots the nodes and configures
them over SDO, NMT-starts them; `activate()` starts the real-time loop (SYNC and RPDOs flow, every
axis streamed its actual position) and runs the CiA 402 enable sequence, after which the axes hold
position; `deactivate()` stops any motion with a controlled stop, disables the drives and stops
the loop; `close()` releases the bus and closes the record.

Commands (`command(verb, request)`) run in the caller's thread (the Zenoh queryable): status, pause
and abort at once, the others one at a time (a second one is refused while one runs; abort cancels
it). Each is validated against the state and either changes what the loop streams (through the
loop's command queue, applied at a cycle's start) or raises CommandError / ValueError with a
one-line reason and changes nothing. Planning (plan_path, plan_move, replan) happens here, never in
the loop.

`motion` is the MotionInterface the laser alignment (gateway.align) drives: current_pose() and
move_to(pose, timeout) through the normal real-time path.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import threading
import time
from pathlib import Path

import can
import numpy as np

from gateway.busload import check_bus_load
from gateway.cia import NMT_OPERATIONAL
from gateway.config import CellConfig
from gateway.daemon.corrections import Corrector
from gateway.kinematics import PosePlatform
from gateway.master import Master, MasterError
from gateway.record import RunRecord
from gateway.rt.clock import Clock
from gateway.rt.loop import CommandError, Job, RtLoop
from gateway.states import LoopState as S
from gateway.trajectory import plan_move

from .jobs import read_job

log = logging.getLogger(__name__)
IMMEDIATE_VERBS = ("status", "pause", "abort")
"""Verbs that never wait behind another command."""


class MotionInterface:
    """Moves through the gateway's real-time path, for routines such as the laser alignment."""

    def __init__(self, gateway: Gateway):
        self._gw = gateway

    def current_pose(self) -> np.ndarray:
        """Target pose in frame A [x, y, z mm, pitch, yaw deg] from the axes' actual positions."""
        return self._gw.platform.forward(np.array(self._gw.loop.current_q()))

    def move_to(self, pose, timeout_s: float = 60.0) -> np.ndarray:
        """Plan a point-to-point move to `pose`, stream it, wait until it ends; returns the pose reached."""
        self._gw.move(pose)
        self._gw.wait_idle(timeout_s)
        return self.current_pose()


class Gateway:
    """See the module docstring. `bus` and `clock` are injectable (virtual bus, stepped clock)."""

    def __init__(
        self,
        cfg: CellConfig,
        bus: can.BusABC | None = None,
        clock: Clock | None = None,
        record: bool = True,
        record_dir: Path | None = None,
    ):
        self.cfg = cfg
        self.platform = PosePlatform.from_config(cfg)
        self.busload = check_bus_load(cfg)
        self.master = Master(cfg, bus, wall_clock=clock is None or not clock.stepped)
        self.record = RunRecord(cfg, record_dir) if record else None
        self.loop = RtLoop(cfg, self.master, clock=clock, record=self.record)
        self.motion = MotionInterface(self)
        self._thread: threading.Thread | None = None
        self._busy = threading.Lock()
        self._running: str | None = None
        """The verb of the long command in progress (start, resume, move, reset, align), or None."""
        self._cancel = threading.Event()
        """Set by abort: the long command in progress stops at its next wait."""
        self._job_ids = itertools.count(1)
        self.corrector = Corrector(self)
        """The vision correction policy (fed by the daemon's CorrectionWorker, or by simulated time)."""
        self.session = None
        """The daemon's Zenoh session (set by run_daemon), for commands that need measurements."""
        self.normals = None
        """A local gateway.align.NormalSource for `align` (a simulation's lasers); None: the laser
        service's normals over the Zenoh session."""

    # -- lifecycle ---------------------------------------------------------------------------
    def configure(self) -> None:
        self.loop.event("busload", **self.busload.as_dict(self.cfg.gateway.max_bus_load))
        self.master.open()
        self.master.boot()
        self.master.configure()
        self.master.start()
        self.master.start_heartbeat()
        self.loop.event("configured", nodes=[link.node_id for link in self.master.links])

    @property
    def sync_source(self) -> str:
        return "kernel (socketcan BCM)" if self.master.kernel_sync else "loop"

    def activate(self) -> None:
        realtime = not self.loop.clock.stepped
        source = self.cfg.gateway.sync_source
        if source == "kernel" and self.cfg.can.interface != "socketcan":
            raise MasterError(f"gateway.sync_source kernel needs socketcan, not {self.cfg.can.interface}")
        if realtime and (source == "kernel" or (source == "auto" and self.cfg.can.interface == "socketcan")):
            self.master.start_kernel_sync(self.cfg.cycle_s)
        # a daemon thread: a process whose main thread died must not go on streaming targets
        self._thread = threading.Thread(
            target=self.loop.run, kwargs={"realtime": realtime}, name="rt-loop", daemon=True
        )
        self._thread.start()
        # the enable sequence reads each drive's statusword from its TPDOs: wait for the first ones
        self._wait(
            lambda: self.loop.running and all(lk.feedback_sync > 0 for lk in self.master.links),
            self.cfg.gateway.boot_timeout_s,
            "the first position feedback of every drive",
        )
        self.loop.begin_enabling()
        self.master.enable()
        self._wait(
            lambda: self.loop.state in (S.IDLE, S.FAULT),
            5 * self.cfg.gateway.enable_timeout_s,
            "the axes to hold position after enabling",
        )
        if self.loop.state == S.FAULT:
            raise MasterError(f"enable: {self.loop.fault.message}")

    @property
    def loop_thread_id(self) -> int | None:
        """Native id of the real-time loop's thread (None before activate)."""
        return self._thread.native_id if self._thread is not None else None

    def deactivate(self) -> None:
        """Controlled stop of any motion, disable every drive, stop the loop (whatever runs)."""
        loop = self.loop
        if self._thread is None:
            return
        self._cancel.set()  # a long command in progress gives up at its next wait
        try:
            with contextlib.suppress(CommandError):  # nothing moving (any more)
                loop.abort()
            self._wait(
                lambda: loop.playback is None or loop.playback.stopped, 30.0, "the controlled stop", True
            )
            loop.begin_disabling("deactivate")  # drives leaving ENABLED is no fault now
            self.master.disable()
        except (MasterError, TimeoutError, CommandError) as exc:
            log.error("deactivate", extra={"fields": {"error": str(exc)}})
        finally:
            loop.stop()
            self._thread.join(timeout=5.0)
            self.master.stop_kernel_sync()
            self._thread = None
        loop.event("deactivated")

    def close(self) -> None:
        self.deactivate()
        self.loop.close()
        self.master.close()
        if self.record is not None:
            self.record.close()

    # -- commands --------------------------------------------------------------------------------
    def command(self, verb: str, request) -> dict:
        """Run one validated command; returns its result object.

        status, pause and abort are answered at once, whatever else runs: abort also cancels an
        align or a reset in progress. The other verbs run one at a time; a second one while one
        runs is refused at once (never queued behind it).
        """
        handler = getattr(self, f"_cmd_{verb}", None)
        if handler is None:
            raise CommandError(f"unknown command {verb!r}")
        if verb == "start":  # the job file is read before anything waits (gateway.daemon.jobs)
            request = read_job(self.cfg, request)
        if verb in IMMEDIATE_VERBS:
            result = handler(request)
        else:
            if not self._busy.acquire(blocking=False):
                raise CommandError(f"busy: {self._running} in progress (abort cancels it)")
            try:
                self._cancel.clear()  # before _running: an abort that sees the command cancels it
                self._running = verb
                result = handler(request)
            finally:
                self._running = None
                self._busy.release()
        if verb != "status":  # a status query is no event: the status is published anyway
            self.loop.event("command", verb=verb, result=result)
        return result

    @property
    def running_command(self) -> str | None:
        """The long command in progress (start, resume, move, reset, align), or None."""
        return self._running

    def _cmd_status(self, request) -> dict:
        return self.status()

    def _cmd_start(self, job_file) -> dict:
        from gateway.trajectory import plan_path

        self.loop.require("start a job", S.IDLE)
        plan = plan_path(self.cfg, path_B=job_file.path_B)
        plans = [plan]
        q_now = np.array(self.loop.commanded_q())
        gap = np.abs(np.asarray(plan.q[0]) - q_now)
        if (gap > np.array(self.loop.end_tol)).any():
            plans.insert(0, self._plan_move(q_now, plan.pose[0]))
        job = Job(job_file.name, plans, id=next(self._job_ids))
        self.loop.start_job(job)
        return {
            "job": job.id,
            "name": job.name,
            "phases": len(plans),
            "duration_s": sum(p.duration for p in plans),
        }

    def _cmd_pause(self, request) -> dict:
        self.loop.pause()
        return {"state": self.loop.state}

    def _cmd_resume(self, request) -> dict:
        self.loop.resume()
        return {"state": self.loop.state}

    def _cmd_abort(self, request) -> dict:
        running = self._running
        self._cancel.set()
        try:
            self.loop.abort()
        except CommandError:
            if running is None:  # nothing moved and nothing was running: say so
                raise
        return {"state": self.loop.state, "cancelled": running}

    def _cmd_move(self, request) -> dict:
        plan = self.move(request.pose)
        return {"state": self.loop.state, "duration_s": plan.duration}

    def _cmd_reset(self, request) -> dict:
        return self.reset()

    def _cmd_align(self, request) -> dict:
        """Laser alignment (gateway.align, settings laser.align) through this gateway's MotionInterface."""
        from gateway.align import ToolFrame, ZenohNormals, align
        from gateway.messaging import KeySpace

        self.loop.require("align", S.IDLE)
        if self.normals is None and self.session is None:
            raise CommandError("align needs the daemon's Zenoh session (laser normals)")
        settings = self.cfg.laser.align
        normals = self.normals or ZenohNormals(self.session, KeySpace(self.cfg.cell_id))
        try:
            result = align(
                self.motion,
                normals,
                self.platform,
                ToolFrame.from_config(self.cfg.laser),
                tolerance_deg=settings.tolerance_deg,
                max_steps=settings.max_steps,
                max_step_deg=settings.max_step_deg,
                timeout_s=request.timeout_s or settings.timeout_s,
                cancelled=self._cancel.is_set,
            )
        finally:
            if normals is not self.normals:
                normals.close()
        self.loop.event("align", **result.to_json())
        return result.to_json()

    # -- command bodies ----------------------------------------------------------------------
    def move(self, pose):
        """Plan and start a point-to-point move to a target pose in A (IDLE only)."""
        self.loop.require("move", S.IDLE)
        pose = np.asarray(pose, dtype=float)
        self.platform.inverse(pose)  # workspace and limits: a clear error naming the axis
        plan = self._plan_move(np.array(self.loop.commanded_q()), pose)
        self.loop.move(plan)
        return plan

    def _plan_move(self, q_start, pose_goal):
        return plan_move(self.platform, q_start, pose_goal, self.cfg.cycle_s)

    def reset(self) -> dict:
        """Clear a fault: recover lost nodes (boot, configure, start), fault-reset and enable the drives."""
        loop, master = self.loop, self.master
        loop.require("reset", S.FAULT)
        self._wait(lambda: loop.playback is None or loop.playback.stopped, 30.0, "the stop ramp")
        now = time.monotonic_ns()
        timeout = int(self.cfg.gateway.heartbeat_timeout_ms * 1e6)
        lost = [
            lk for lk in master.links if lk.nmt_state != NMT_OPERATIONAL or now - lk.heartbeat_ns > timeout
        ]
        for link in lost:
            link.active = False
        try:
            if lost:
                master.boot(lost)
                master.configure(lost)
                master.start(lost)
                # their position as it is now before the loop streams to them again (the last one
                # read may be from before they fell out, and they hold the target they last took)
                self._require_feedback(lost)
        finally:
            for link in lost:
                link.active = True
        off = [lk for lk in master.links if lk in lost or lk.state != "OPERATION ENABLED"]
        master.enable(off)
        self._wait(lambda: all(loop.enabled), 2.0, "the loop to see every drive enabled")
        self._require_feedback()
        loop.clear_fault()
        return {
            "state": loop.state,
            "recovered": [lk.axis for lk in lost],
            "re_enabled": [lk.axis for lk in off],
        }

    def _require_feedback(self, links=None, fresh_cycles: int = 2) -> None:
        """Every drive's (or these links') position TPDO is current, within a heartbeat timeout: a
        node that fell silent is not back merely because its heartbeat is not overdue yet
        (MasterError if not)."""
        master = self.master
        timeout = self.cfg.gateway.heartbeat_timeout_ms / 1000
        links = master.links if links is None else links

        def stale() -> list:
            return [lk for lk in links if master.sync_count - lk.feedback_at > fresh_cycles]

        try:
            self._wait(lambda: not stale(), timeout, "position feedback")
        except TimeoutError as exc:
            if late := stale():  # else it arrived just at the deadline
                names = ", ".join(lk.label for lk in late)
                raise MasterError(
                    f"reset: no position feedback from {names} within {timeout:g} s; the fault stays"
                ) from exc

    # -- status ------------------------------------------------------------------------------
    def status(self) -> dict:
        snap = self.loop.snapshot()
        snap["corrections"] = self.corrector.status()
        snap["cell_id"] = self.cfg.cell_id
        return snap

    def wait_idle(self, timeout: float) -> None:
        """Wait until the current move or job has ended (IDLE); CommandError on FAULT."""
        self._wait(lambda: self.loop.state in (S.IDLE, S.FAULT), timeout, "the motion to end")
        if self.loop.state == S.FAULT:
            raise CommandError(f"motion stopped by a fault: {self.loop.fault.message}")

    def _wait(self, predicate, timeout: float, what: str, shutting_down: bool = False) -> None:
        """Wait for `predicate`; TimeoutError after `timeout`, CommandError once abort cancelled the
        command in progress (not while shutting down, which cancels it itself)."""
        deadline = time.monotonic() + timeout
        while not predicate():
            if not shutting_down and self._running is not None and self._cancel.is_set():
                raise CommandError(f"{self._running} cancelled by abort while waiting for {what}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")
            time.sleep(0.002)


__all__ = ["CommandError", "Gateway", "MotionInterface"]
