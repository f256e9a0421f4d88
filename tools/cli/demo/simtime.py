"""The whole cell in simulated time: `cellgate demo --sim-time`.

The same daemon code (Gateway: master, real-time loop, run record, Corrector), the same simulated
drives on python-can's virtual bus, the plant, the camera renderer and the vision service, on a
`SteppedClock` instead of the wall clock: as fast as the CPU allows, and deterministic for a seed.

Every cycle, in the loop's thread (SteppedClock.on_tick, right before the cycle's SYNC):
- a camera frame is due every 1 / camera.rate_hz s of simulated time from the job's start: the
  plant gives the true target pose in the real nacelle frame for the drives' actual positions, and
  a worker process (simvision.VisionWorker) renders it (seeded noise) and measures it, while the
  loop simulates on;
- the pose is delivered to the Corrector at its frame's time plus the vision's processing latency,
  modelled from the service's measured times (VISION_LATENCY_S per stage), not from this
  machine's, so the outcome does not depend on how busy the machine is; the loop waits for the
  worker only when a pose may be due;
- the Corrector's tick runs every TICK_NS of simulated time (the final alignment's steps);
- from the job's end on, the loop and this module's driver (the drilling alignment) take turns
  (simturns.Turns), so the driver's work takes no simulated time.

The camera renders and the vision service measures a centred window of the sensor that holds the
target over the whole path (`sensor_window`): the same camera, seven times fewer pixels than the
full frame (the rest of a simulated frame is background).

Wall-clock supervision (heartbeat ages, the drives' SYNC-loss watchdog) is meaningless in simulated
time, where a cycle that waits for the vision worker takes 0.1 s of wall time and none of simulated
time: those windows are opened wide; everything the loop decides on its own clock runs as in the
daemon.
"""

from __future__ import annotations

import heapq
import tempfile
import time
import uuid
from collections import deque
from pathlib import Path

import numpy as np
import yaml

from drives.driveset import DriveSet
from gateway.align import ToolFrame
from gateway.canbus import open_bus
from gateway.config import AXIS_NAMES, CellConfig, load_config
from gateway.daemon import Gateway
from gateway.errors import CellgateError
from gateway.messaging.gateway import AlignRequest, StartRequest
from gateway.record import STATES, read_record
from gateway.rt.clock import SteppedClock
from gateway.trajectory.path import load_path
from vision.laser.calibration import load_calibration
from vision.laser.normal import NormalEstimator
from vision.laser.sensors import SimulatedSensors
from vision.laser.sim import PanelLaser

from .cell import CAMERA_RATE_HZ, ProgressLine, drilling_figures, record_figures
from .plant import CalibrationError, CellPlant, drilling_tool
from .simturns import TurnMotion, Turns
from .simvision import VisionWorker, VisionWorkerError

VISION_LATENCY_S = {"ellipse": 0.15, "lowrank": 0.15, "track": 0.09, "none": 0.09}
"""Capture to publication per stage, s: the service's medians on full 2048 x 1536 frames at the
standard path's ranges, 1-4 m, with the pixel fit (measured on the 2-core development machine: full
solve 124-309 ms, tracking 44-170 ms, the longest at 1 m), plus a few ms of transport."""
MIN_LATENCY_NS = round(min(VISION_LATENCY_S.values()) * 1e9)
TICK_NS = 20_000_000
FEEDBACK_WAIT_S = 60.0
"""How long (wall clock) a cycle waits for the drives' answers to its SYNC: on a stepped clock the
loop goes on only once they answered. At 5 s a loaded machine once starved the drives' thread past
it, and trial 15 of 50 faulted on a following error that was no more than stale feedback (its rerun
landed at 0.067 mm)."""


def sensor_window(base: CellConfig) -> dict:
    """The camera section for a centred window of the sensor that holds the target at the path's
    nearest range (plus the calibration errors' offsets): the same pinhole, the same pixels where
    the target is, a fraction of the pixels to render and measure."""
    cam = base.camera
    nearest = cam.distance_mm - float(max(row[0] for row in load_path(base)))
    radius = max(base.target.ring_edges_mm) * max(cam.fx, cam.fy) / max(nearest, 100.0)
    half = int(np.ceil((1.5 * radius + 64) / 32) * 32)
    w, h = min(cam.width, 2 * half), min(cam.height, 2 * half)
    x0, y0 = round(cam.cx + 0.5 - w / 2), round(cam.cy + 0.5 - h / 2)
    return {"width": w, "height": h, "cx": cam.cx - x0, "cy": cam.cy - y0}


def sim_config(base: CellConfig, workdir: Path) -> CellConfig:
    """The base cell for a simulated-time run: a private virtual channel, the record in workdir,
    wall-clock windows opened (see the module docstring), the camera's sensor window, the drilling
    tool at the installed engine (plant.drilling_tool)."""
    data = base.model_dump(mode="json")
    data["camera"].update(sensor_window(base))
    for section, key in (("trajectory", "path"), ("drives", "eds"), ("laser", "calibration")):
        if data[section].get(key):
            data[section][key] = str(base.resolve(data[section][key]))
    data["can"].update(interface="virtual", channel=f"sim-{uuid.uuid4().hex[:8]}")
    data["gateway"].update(record_dir=str(workdir / "runs"), rt_priority=0, heartbeat_timeout_ms=60000.0)
    data["camera"]["rate_hz"] = CAMERA_RATE_HZ
    data["laser"]["tool_in_A"] = drilling_tool(base)
    path = workdir / "cell.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return load_config(path)


class SimCamera:
    """Camera, vision service and the hand-over of poses, run from the stepped clock's tick."""

    def __init__(
        self,
        cfg: CellConfig,
        gw: Gateway,
        clock: SteppedClock,
        plant: CellPlant,
        worker: VisionWorker,
        corrected: bool,
    ):
        self.cfg, self.gw, self.clock, self.plant, self.corrected = cfg, gw, clock, plant, corrected
        self.worker = worker
        self.period_ns = round(1e9 / cfg.camera.rate_hz)
        self.next_frame_ns = 0
        self.next_tick_ns = 0
        self.seq = 0
        self.taken: deque[tuple[int, int]] = deque()  # (taken at, seq) of frames with the worker
        self.failure: VisionWorkerError | None = None
        self.due: list[tuple[int, int, dict]] = []
        self.frames = 0
        self.started = False

    def on_tick(self, now_ns: int) -> None:
        """Everything of this cycle, in integer nanoseconds from the job's start (exact, so a run
        does not depend on how many cycles the start-up took)."""
        loop, corrector = self.gw.loop, self.gw.corrector
        snap = loop.snapshot_now
        if not self.started:
            if snap.job is None:
                return
            self.started = True
            self.clock.epoch_ns = now_ns - 10**9  # the job starts at stamp 1.0 s
            return  # this snapshot was stamped before the epoch: begin with the next one
        rel = now_ns - self.clock.epoch_ns
        t = self.clock.stamp()
        self._collect(rel)
        while self.due and self.due[0][0] <= rel:
            _, _, message = heapq.heappop(self.due)
            corrector.handle(message, t)
        if self.corrected and self.failure is None and rel >= self.next_frame_ns:
            self.next_frame_ns = max(self.next_frame_ns, rel) + self.period_ns
            self._frame(rel, snap)
        if rel >= self.next_tick_ns:
            self.next_tick_ns = rel + TICK_NS
            corrector.tick(t)

    def _frame(self, rel_ns: int, snap) -> None:
        q = self.plant.platform.joints.from_counts(np.array(snap.actual))
        # stamped when the axes were there
        try:
            self.worker.submit(self.seq, self.plant.target_in_B(q), snap.actual_stamp)
        except VisionWorkerError as exc:
            self.failure = exc
            return
        self.taken.append((rel_ns, self.seq))
        self.seq += 1

    def _collect(self, rel_ns: int) -> None:
        """The poses of frames taken at least the shortest latency ago, each due at its frame's time
        plus its stage's latency: the worker's answer is awaited here, the simulated clock standing
        still meanwhile."""
        while self.failure is None and self.taken and self.taken[0][0] + MIN_LATENCY_NS <= rel_ns:
            taken_ns, seq = self.taken.popleft()
            try:
                pose = self.worker.next_pose()
            except VisionWorkerError as exc:  # no more frames; the run ends with it (run_sim)
                self.failure = exc
                return
            self.frames += 1
            heapq.heappush(self.due, (taken_ns + round(VISION_LATENCY_S[pose["stage"]] * 1e9), seq, pose))


def run_sim(
    base: CellConfig,
    error: CalibrationError,
    corrected: bool,
    seed: int = 1,
    log=print,
    keep: Path | None = None,
    timeout_s: float = 900.0,
) -> dict:
    """One run of the standard path in simulated time; the RUN object of `cellgate demo --json`."""
    with tempfile.TemporaryDirectory(prefix="cellgate-sim-") as tmp:
        workdir = Path(tmp) if keep is None else keep
        workdir.mkdir(parents=True, exist_ok=True)
        cfg = sim_config(base, workdir)
        plant = CellPlant(cfg, error)
        clock = SteppedClock()
        drives = DriveSet(cfg, lambda: open_bus(cfg.can)).start(clock=False)  # both open and shut down
        gw = Gateway(cfg, clock=clock)  # their buses: the sim's private channel
        gw.loop.feedback_wait_s = FEEDBACK_WAIT_S
        worker = VisionWorker(cfg, seed)  # its start-up runs beside the gateway's configure()
        camera = SimCamera(cfg, gw, clock, plant, worker, corrected)
        turns = Turns(gw)
        gw.motion = TurnMotion(gw, turns)

        def on_tick(now_ns: int) -> None:
            camera.on_tick(now_ns)
            turns.tick()

        clock.on_tick = on_tick
        gw.normals = _lasers(cfg, gw, plant)
        wall0 = time.monotonic()
        try:
            gw.configure()
            gw.activate()
            gw.loop.submit(lambda: _answer_in_the_loop(drives, clock))
            started = gw.command("start", StartRequest())
            kind = "corrected" if corrected else "uncorrected"
            log(f"{kind} run (simulated time): job {started['job']} started")
            # the cell is this thread's from the job's end on: the loop stands while it is not moving
            turns.run_until(
                lambda: _ended(gw.loop.snapshot_now, gw.corrector, cfg), timeout_s, _progress(gw, camera, log)
            )
            if camera.failure is not None:
                raise camera.failure
            status = gw.status()
            drilling = None
            if corrected and status["job"] and status["job"]["state"] == "completed":
                sim0 = clock.stamp()
                try:
                    # its timeouts are of wall time, which a simulated move takes as the CPU allows
                    result = gw.command("align", AlignRequest(timeout_s=600.0))
                except CellgateError as exc:
                    result = {"converged": False, "reason": str(exc), "steps": []}
                q = plant.platform.joints.from_counts(np.array(gw.loop.snapshot_now.actual))
                drilling = drilling_figures(plant, result, q, clock.stamp() - sim0)
            last_cycle = gw.loop.snapshot_now.cycle  # the loop stands: what follows is shutting down
        finally:
            turns.release()
            gw.close()
            drives.stop()
            worker.close()
        wall = time.monotonic() - wall0
        counts = np.array([status["axes"][n]["actual_counts"] for n in AXIS_NAMES])
        q_end = plant.platform.joints.from_counts(counts)
        distance, angle = plant.error_to(q_end, load_path(cfg)[-1])
        header, cycles, events = read_record(gw.record.path)
        # from the job's start: the start-up before it takes as many cycles as the machine allows
        running = np.flatnonzero(cycles["state"] == STATES.index("RUNNING"))
        cycles = cycles[running[0] :] if len(running) else cycles
        cycles = cycles[cycles["cycle"] <= last_cycle]
        c = status["corrections"]
        job = status["job"]
        # by cycle count: t_s is a difference of large floats, its last digits vary with the start-up
        simulated = int(cycles["cycle"][-1] - cycles["cycle"][0]) * cfg.cycle_s if len(cycles) else 0.0
        return {
            "final_position_error_mm": distance,
            "final_angle_error_deg": angle,
            "corrections": int(c.get("applied", 0)),
            "corrections_refused": int(c.get("rejected", 0)) + int(c.get("invalid", 0)),
            "poses_fused": int(c.get("fused", 0)),
            "refused_by_reason": c.get("by_reason", {}),
            "final_alignment": c.get("final"),
            "drilling": drilling,
            "estimate": c.get("estimate"),
            "job": job["state"] if job else None,
            "fault": status["fault"]["message"] if status["fault"] else None,
            "frames": camera.frames,
            **record_figures(cfg, header, cycles, events),
            "simulated_s": simulated,
            "wall_s": wall,
        }


def _answer_in_the_loop(drives: DriveSet, clock: SteppedClock) -> None:
    """From the next cycle on the drives answer each SYNC in the loop's thread (DriveSet.pump), not
    in a receive thread of their own: a frame no longer goes from thread to thread, which had cost
    a cycle about 1 ms of waiting, more than the cycle's work. Run in the loop's thread at a cycle's
    start (RtLoop.submit), when the last SYNC is answered and nothing is on its way to the drives."""
    drives.take_reception()
    clock.on_sync = drives.pump


def _lasers(cfg: CellConfig, gw: Gateway, plant: CellPlant) -> PanelLaser:
    """The tool's lasers on the skin at the drilling point, at the axes' actual positions, with the
    laser service's estimator and calibration: the `align` command's normals in simulated time."""
    tool = ToolFrame.from_config(cfg.laser)
    estimator = NormalEstimator.from_config(cfg.laser, load_calibration(cfg.resolve(cfg.laser.calibration)))

    def pose_now() -> np.ndarray:
        counts = np.array(gw.loop.snapshot_now.actual)
        return plant.platform.forward(plant.platform.joints.from_counts(counts))

    sensors = SimulatedSensors.from_config(cfg.laser)
    return PanelLaser(sensors, estimator, plant.drilling_panel(), tool.rotation, tool.position, pose_now)


def _progress(gw: Gateway, camera: SimCamera, log):
    """The progress line, shown about every 0.2 s of wall time while the job runs; a failure of the
    vision worker ends the run."""
    line = ProgressLine(log)

    def show() -> None:
        if camera.failure is not None:
            raise camera.failure
        snap = gw.loop.snapshot_now
        job = snap.job
        if job is not None:
            pb = snap.playback
            progress = pb.progress if pb is not None and snap.job is gw.loop.job else 1.0
            line.show(job.phase, len(job.plans), progress, gw.corrector.status()["applied"])

    return show


def _ended(snap, corrector, cfg: CellConfig) -> bool:
    """The job and its final alignment have ended (checked by the loop at every tick)."""
    job = snap.job
    if snap.fault is not None or (job is not None and job.state in ("aborted", "faulted")):
        return True
    if job is None or job.state != "completed" or snap.state != "IDLE":
        return False
    corrections = corrector.status()
    final, estimate = corrections.get("final"), corrections.get("estimate") or {}
    if not (cfg.correction.final_align and estimate.get("trusted")):
        return True
    return bool(final) and final["state"] in ("done", "failed")
