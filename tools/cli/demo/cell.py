"""One demo run of the simulated cell, and the figures of its run record."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import yaml

from gateway.canbus import MULTICAST_GROUP
from gateway.config import AXIS_NAMES, CellConfig, load_config
from gateway.daemon.client import DaemonClient, DaemonError
from gateway.kinematics import JointSpace
from gateway.messaging import KeySpace, open_session
from gateway.record import STATES, latest_record, read_record
from gateway.trajectory.path import load_path

from .plant import CalibrationError, CellPlant, drilling_tool

CAMERA_RATE_HZ = 2.0
"""Frame rate of the demo's simulated camera: rendering is the costliest part of the simulation and
shares the two cores with the real-time loop."""
CAMERA_LATENCY_S = 3.0
"""correction.max_age_s for the demo: the simulated camera renders a 2048x1536 frame in 0.3-1.5 s on
this 2-core machine (a real camera delivers in tens of ms). Corrections are taken against the
planned pose at the frame's stamp, so the latency costs only correction rate, never accuracy."""

_PATH_FIELDS = (("trajectory", "path"), ("drives", "eds"), ("laser", "calibration"), ("zenoh", "config_file"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def demo_config(base: CellConfig, workdir: Path, drives_process: bool = False) -> Path:
    """The base cell as a standalone file in `workdir`: a fresh loopback port, the bus (a virtual
    channel, or udp_multicast for drives in their own process), absolute paths, the run record in
    workdir/runs, the demo camera's latency allowance and the drilling tool at the installed
    engine (plant.drilling_tool)."""
    workdir.mkdir(parents=True, exist_ok=True)
    data = base.model_dump(mode="json")
    for section, key in _PATH_FIELDS:
        if data[section].get(key):
            data[section][key] = str(base.resolve(data[section][key]))
    data["zenoh"]["endpoint"] = f"tcp/127.0.0.1:{free_port()}"
    if drives_process:
        data["can"].update(interface="udp_multicast", channel=MULTICAST_GROUP)
    else:
        data["can"].update(interface="virtual", channel=f"demo-{uuid.uuid4().hex[:8]}")
    data["gateway"]["record_dir"] = str(workdir / "runs")
    data["laser"]["tool_in_A"] = drilling_tool(base)
    data["correction"]["max_age_s"] = CAMERA_LATENCY_S
    data["camera"]["rate_hz"] = CAMERA_RATE_HZ
    # The simulated drives share this process (and its GIL) with the loop: SCHED_FIFO keeps the
    # loop's deadlines (set_realtime falls back to normal scheduling where it is not permitted).
    data["gateway"]["rt_priority"] = max(data["gateway"]["rt_priority"], 50)
    # ... and stalls of a few tens of ms still happen there (Python threads, two cores shared with
    # the camera renderer and the replans), which real drives on their own hardware never see: the
    # simulated drives' SYNC-loss window, the gateway's feedback-loss window and its overrun limit
    # are widened to 100 ms. The timing figures of the run report every such stall.
    data["drives"]["sync_loss_periods"] = max(data["drives"]["sync_loss_periods"], 50)
    data["gateway"]["feedback_loss_cycles"] = max(data["gateway"]["feedback_loss_cycles"], 50)
    data["gateway"]["overrun_limit"] = max(data["gateway"]["overrun_limit"], 50)
    # The gateway computes following error against the target of the SYNC a TPDO arrived in; drives
    # that answer a few cycles late (in the daemon's GIL, or a process sharing the two cores with the
    # renderer) inflate it by speed x delay. The windows are tripled here; the run's
    # max_following_error_mm reports what was seen.
    for axis in data["axes"].values():
        axis["following_error_window"] = 3 * axis["following_error_window"]
    path = workdir / "cell.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def run_once(
    base: CellConfig,
    error: CalibrationError,
    corrected: bool,
    timeout_s: float = 600.0,
    log=print,
    drives_process: bool = False,
    keep: Path | None = None,
) -> dict:
    """Run the standard path once on the simulated cell; the RUN object of `cellgate demo --json`.

    drives_process: the simulated drives as a `cellgate drives` process on udp_multicast (this
    process must be in a loopback-only network namespace), else inside the daemon (virtual bus).
    keep: a directory to run in and keep (config, process logs, run record); default a temporary one.
    """
    with tempfile.TemporaryDirectory(prefix="cellgate-demo-") as tmp:
        workdir = Path(tmp) if keep is None else keep
        cfg_path = demo_config(base, workdir, drives_process)
        cfg = load_config(cfg_path)
        # The daemon is a process of its own, as on the cell PC: nothing here shares its GIL.
        run = ["cellgate.main", "run", "--config", str(cfg_path)]
        drives = None
        if drives_process:
            # A real drive answers within its cycle whatever the PC does: the simulator gets a real-time
            # priority just below the loop's, or the camera renderer delays its TPDOs by 100s of ms
            # and the images show the axes where they were (stamped when they were read).
            drives = _spawn(
                workdir,
                "drives",
                ["cellgate.main", "drives", "--config", str(cfg_path)],
                fifo=cfg.gateway.rt_priority - 5,
            )
        daemon = _spawn(workdir, "gateway", run if drives_process else [*run, "--sim-drives"])
        procs: list[subprocess.Popen] = []
        try:
            with DaemonClient(cfg) as client:
                status = _wait_ready(client, daemon)
                if corrected:
                    procs = _start_vision(cfg_path, error, workdir)
                    _wait_first_pose(cfg, procs)
                log(f"{'corrected' if corrected else 'uncorrected'} run: job started")
                started = client.command("start")
                status = _wait_job(client, started["job"], timeout_s, log)
                plant = CellPlant(cfg, error)
                drilling = None
                if corrected and status.job.state == "completed":
                    drilling = _drill(client, plant)
            counts = np.array([status.axes[n].actual_counts for n in AXIS_NAMES])
            distance, angle = plant.error_to(plant.platform.joints.from_counts(counts), load_path(cfg)[-1])
            corrections = int(status.corrections.get("applied", 0))
            final = status.corrections.get("final")
        finally:
            for p in [*procs, daemon, *([drives] if drives else [])]:
                _stop(p)
        header, cycles, events = read_record(latest_record(workdir / "runs"))
        return {
            "final_position_error_mm": distance,
            "final_angle_error_deg": angle,
            "corrections": corrections,
            "final_alignment": final,
            "drilling": drilling,
            "job": status.job.state if status.job else None,
            "fault": status.fault.message if status.fault else None,
            **record_figures(cfg, header, cycles, events),
        }


def _drill(client: DaemonClient, plant: CellPlant) -> dict:
    """The drilling step through the daemon: `align` over Zenoh, then the true normal error."""
    wall0 = time.monotonic()
    try:
        result = client.command("align", timeout=120.0)
    except DaemonError as exc:
        result = {"converged": False, "reason": str(exc), "steps": []}
    after = client.next_status()
    q = plant.platform.joints.from_counts(np.array([after.axes[n].actual_counts for n in AXIS_NAMES]))
    return drilling_figures(plant, result, q, time.monotonic() - wall0)


def drilling_figures(plant: CellPlant, result: dict, q, seconds: float) -> dict:
    """The drilling step's outcome: the daemon's `align` result and the true normal error after it."""
    return {
        "converged": bool(result.get("converged")),
        "steps": len(result.get("steps", [])),
        "measured_tilt_deg": result.get("tilt_deg"),
        "normal_error_deg": plant.normal_error(plant.drilling_panel(), q),
        "seconds": seconds,
        "reason": result.get("reason"),
    }


def record_figures(cfg: CellConfig, header: dict, cycles: np.ndarray, events: list[dict]) -> dict:
    """Following error, limit violations, pauses and cycle timing over the job, from the run record."""
    moving = np.isin(cycles["state"], [STATES.index(s) for s in ("RUNNING", "MOVING", "PAUSING", "STOPPING")])
    job = cycles[moving] if moving.any() else cycles
    joints = JointSpace(cfg.axes)
    mm = [i for i, n in enumerate(AXIS_NAMES) if n != "C"]
    q = joints.from_counts(cycles["cmd"])
    dt = cfg.cycle_s
    # Velocity from consecutive targets; acceleration over a 5-cycle stride, where one count of
    # quantization is below 2% of amax (a 1-cycle second difference of counts is mostly quantization).
    v = np.abs(np.diff(q, axis=0)) / dt
    s = 5
    a = np.abs(q[2 * s :] - 2 * q[s:-s] + q[: -2 * s]) / (s * dt) ** 2 if len(q) > 2 * s else np.zeros((0, 5))
    outside = (q < joints.lower - 1e-9) | (q > joints.upper + 1e-9)
    violations = int(outside.any(axis=1).sum() + (v > joints.vmax * 1.01).any(axis=1).sum())
    violations += int((a > joints.amax * 1.02).any(axis=1).sum())
    jitter = np.abs(cycles["jitter_us"]).astype(float)
    missed = int(np.maximum(np.diff(cycles["cycle"].astype(np.int64)) - 1, 0).sum())
    paused = any(e.get("kind") == "state" and e.get("state") in ("PAUSING", "PAUSED") for e in events)
    return {
        "max_following_error_mm": float(np.abs(job["ferr"][:, mm]).max()) if len(job) else 0.0,
        "limit_violations": violations,
        "paused": paused,
        "cycle": {
            "period_ms": float(np.median(np.diff(cycles["t_s"]))) * 1e3 if len(cycles) > 1 else cfg.cycle_ms,
            "jitter_p99_us": float(np.percentile(jitter, 99)) if len(jitter) else 0.0,
            "missed": missed,
            "cycles": len(cycles),
        },
    }


def _spawn(workdir: Path, name: str, args: list[str], nice: int = 0, fifo: int = 0) -> subprocess.Popen:
    """`python -m ARGS` as a child process, its output in workdir/NAME.log; `fifo` > 0: SCHED_FIFO
    at that priority where permitted (else the normal scheduler at `nice`)."""

    def realtime() -> None:
        with contextlib.suppress(PermissionError, OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))

    with open(workdir / f"{name}.log", "w") as out:
        return subprocess.Popen(
            ["nice", "-n", str(nice), sys.executable, "-m", *args],
            stdout=out,
            stderr=subprocess.STDOUT,
            preexec_fn=realtime if fifo > 0 else None,
        )


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM (a controlled stop for the daemon), then SIGKILL after 20 s."""
    proc.terminate()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _wait_ready(client: DaemonClient, daemon: subprocess.Popen) -> object:
    deadline = time.monotonic() + 60.0
    status = None
    while time.monotonic() < deadline:
        if daemon.poll() is not None:
            raise DaemonError(f"the gateway daemon exited ({daemon.returncode}) before it was ready")
        try:
            status = client.next_status(timeout=1.0)
        except DaemonError:
            continue
        if status.state == "IDLE":
            return status
        if status.state == "FAULT":
            break
    seen = "no status published" if status is None else f"state {status.state}"
    if status is not None and status.fault is not None:
        seen += f": {status.fault.message}"
    raise DaemonError(f"the gateway daemon did not become ready (IDLE) within 60 s ({seen})")


def _start_vision(cfg_path: Path, error: CalibrationError, workdir: Path) -> list[subprocess.Popen]:
    """The camera and the lasers with their services."""
    err = ["--yaw-error", str(error.yaw_deg), "--pitch-error", str(error.pitch_deg), "--offset"]
    err += [str(v) for v in error.offset_mm]
    cfg = ["--config", str(cfg_path)]
    # Below the gateway's priority, as on a cell PC where the motion loop comes first.
    return [
        _spawn(workdir, "vision", ["cellgate.main", "vision", *cfg], nice=10),
        _spawn(workdir, "camera", ["cellgate.demo.camera_feed", *cfg, *err], nice=10),
        _spawn(workdir, "laser", ["cellgate.main", "laser", *cfg, "serve"], nice=5),
        _spawn(workdir, "lasers", ["cellgate.demo.laser_feed", *cfg, *err], nice=5),
    ]


def _wait_first_pose(cfg: CellConfig, procs: list[subprocess.Popen], timeout_s: float = 120.0) -> None:
    """Wait until the vision service has published a pose, so the job starts with vision running."""
    seen = threading.Event()
    session = open_session(cfg)
    sub = session.declare_subscriber(KeySpace(cfg.cell_id).vision_pose, lambda _s: seen.set())
    try:
        deadline = time.monotonic() + timeout_s
        while not seen.wait(0.5):
            dead = [p for p in procs if p.poll() is not None]
            if dead or time.monotonic() > deadline:
                raise DaemonError(
                    f"the vision pipeline did not publish a pose (exited: {[p.args[2:4] for p in dead]})"
                )
    finally:
        sub.undeclare()
        session.close()


def _final_done(status) -> bool:
    """The final alignment at rest (correction.final_align) has ended, or will not run."""
    c = status.corrections
    if not (c.get("estimate") or {}).get("trusted"):
        return True
    final = c.get("final")
    return bool(final) and final["state"] in ("done", "failed")


def _wait_job(client: DaemonClient, job_id: int, timeout_s: float, log) -> object:
    deadline = time.monotonic() + timeout_s
    progress = ProgressLine(log)
    while time.monotonic() < deadline:
        status = client.next_status(timeout=5.0)
        job = status.job
        if job is None or job.id != job_id:
            continue
        if job.state in ("aborted", "faulted") or status.fault is not None:
            return status
        if job.state == "completed" and status.state == "IDLE" and _final_done(status):
            return status
        done = 1.0 if job.state == "completed" else 0.0  # a move after the job carries no job progress
        progress.show(job.phase, job.phases, job.progress or done, status.corrections.get("applied", 0))
    raise DaemonError(f"job {job_id} did not end within {timeout_s:g} s")


class ProgressLine:
    """The demo's progress lines: one per tenth of each phase, and one whenever a correction is applied."""

    def __init__(self, log):
        self.log = log
        self.shown: tuple | None = None

    def show(self, phase: int, phases: int, progress: float, applied: int) -> None:
        step = (phase, int(10 * progress), applied)
        if step != self.shown:
            self.shown = step
            self.log(f"  phase {phase + 1}/{phases} {100 * progress:5.1f}%  corrections {applied}")
