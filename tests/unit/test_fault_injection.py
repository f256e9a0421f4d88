"""Fault injection on the host: each fault of docs/faults.md's "real-time loop" section that needs
more than a drive fault, injected mid-job (or at idle), and the reaction it must get.

In-process (the real Gateway, the simulated drives, python-can's virtual bus, as in
test_gateway_loop.py): an EMCY storm and junk frames sent by a third bus on the same channel, an
NMT stop-all, delayed TPDOs. The daemon in its own process (`cellgate run --sim-drives`) where a
process must be killed or its Zenoh link cut. Times are bounded generously (a loaded 2-core
machine); the measured ones are printed (`pytest -s`) for docs/faults.md.
"""

from __future__ import annotations

import contextlib
import logging
import random
import signal
import socket
import struct
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
import yaml

from cellgate.demo.cell import _spawn, _stop, _wait_job, _wait_ready, demo_config
from gateway.config import AXIS_NAMES, load_config
from gateway.daemon.client import DaemonClient, DaemonError
from gateway.record import STATES, latest_record, read_record
from gateway.rt.loop import Job
from tests.unit.test_gateway_loop import Q1, cell, line_plan, wait_for

__all__ = ["cell"]  # the in-process cell fixture of test_gateway_loop

STOP_BOUND_S = 5.0
"""Injection to the controlled stop's end, s: generous (the stop ramp itself takes < 1 s)."""
JOB_BOUND_S = 60.0
"""A job of a few seconds to its end: a loaded machine skips cycles, and the plan waits for them."""


def wide(**gateway) -> dict:
    """Overrides for `cell`: supervision windows wide enough that a stall of this shared machine
    (hundreds of ms, seen with a load of 9 on 2 cores) faults nothing before the injection does;
    each test keeps the one window its fault must trip at its real value."""
    axes = {
        n: {"following_error_window": 5 * a.following_error_window} for n, a in load_config().axes.items()
    }
    g = {"feedback_loss_cycles": 500, "heartbeat_timeout_ms": 2000.0, "enable_timeout_s": 3.0}
    g |= {"overrun_limit": 1000, "stall_limit_ms": 2000.0}
    return {"axes": axes, "gateway": g | gateway, "drives": {"sync_loss_periods": 500}}


def third_bus(cfg) -> can.BusABC:
    """Another node on the cell's virtual channel: a faulty device, or a stranger on the bus."""
    return can.Bus(interface="virtual", channel=cfg.can.channel)


def record_of(gw):
    gw.loop.flush_events()
    gw.record.flush()
    return read_record(gw.record.path)


def assert_no_step_beyond_the_plan(cfg, rows, plan, taken=None) -> None:
    """No commanded target moved further in one cycle than the plan's own largest step (+1 count);
    `taken`: only the steps between two rows where it is True."""
    cpu = np.array([cfg.axes[n].counts_per_unit for n in AXIS_NAMES])
    planned = np.abs(np.diff(plan.q, axis=0)).max(axis=0) * cpu + 1
    steps = np.abs(np.diff(rows["cmd"].astype(np.int64), axis=0))
    if taken is not None:
        steps = steps[taken[1:] & taken[:-1]]
    steps = steps.max(axis=0)
    assert (steps <= planned).all(), dict(zip(AXIS_NAMES, (steps / planned).round(2)))


SLIDERS_MM = 0.5
"""Issue 16: B1 and B2 drive one scissor; through every fault their actual difference (the
platform's pitch) stays within the plan's own deviation of it plus this much."""


def assert_sliders_together(cfg, rows) -> None:
    """The sliders' actual difference against the commanded one: in the rows of a fault and its stop
    no further off than anywhere else in the run (their following lags) plus SLIDERS_MM."""
    b1, b2 = cfg.axes["B1"].counts_per_unit, cfg.axes["B2"].counts_per_unit
    actual = rows["actual"][:, 2] / b1 - rows["actual"][:, 3] / b2
    cmd = rows["cmd"][:, 2] / b1 - rows["cmd"][:, 3] / b2
    off = np.abs(actual[1:] - cmd[:-1])  # a row's actual answers the previous row's target
    faulted = (rows["state"] == STATES.index("FAULT"))[1:]
    own = off[~faulted].max() if (~faulted).any() else 0.0
    assert off.max() <= own + SLIDERS_MM, (off.max(), own)


def stop_times(events, injected_wall: float) -> tuple[float, float]:
    """(s from the injection to FAULT, s from the injection to the job paused at rest), from the
    record's events (their wall time, stamped where the loop decided)."""
    fault = next(e for e in events if e["kind"] == "state" and e["new"] == "FAULT")
    paused = next(e for e in events if e["kind"] == "job_paused")
    return fault["wall"] - injected_wall, paused["wall"] - injected_wall


def fault_logged(caplog, kind: str) -> bool:
    return any(
        r.getMessage() == "state" and getattr(r, "fields", {}).get("cause", {}).get("kind") == kind
        for r in caplog.records
    )


def resume_after_reset(gw) -> None:
    loop = gw.loop
    assert gw.reset()["state"] == "PAUSED"
    loop.resume()
    wait_for(lambda: loop.state == "IDLE", JOB_BOUND_S, loop=loop)
    assert loop.job.state == "completed" and loop.fault is None


# -- CAN: a third node on the bus -------------------------------------------------------------------
def test_an_emcy_storm_stops_the_cell_once_and_reset_resumes(cell, caplog):
    """5000 EMCY frames of node 3 (B1) in 0.5 s, a stuck producer: the first one faults the cell
    (controlled stop along the path); the storm neither stalls the loop nor grows its queue (32
    kept per node), and after it a reset and resume complete the job."""
    caplog.set_level(logging.INFO, logger="gateway.rt.loop")
    cfg, drives, gw = cell(**wide())
    loop = gw.loop
    plan = line_plan(cfg, loop.current_q(), Q1, 3.0)
    loop.start_job(Job("line", [plan], id=1))
    wait_for(lambda: loop.playback.u > 300)
    emcy = struct.pack("<HB5x", 0x5441, 0x21)  # code, error register, no manufacturer bytes
    frame = can.Message(arbitration_id=0x80 + 3, data=emcy, is_extended_id=False)
    with third_bus(cfg) as bus:
        injected = time.time()
        for burst in range(50):
            for _ in range(100):
                bus.send(frame)
            time.sleep(max(0.0, injected + 0.01 * (burst + 1) - time.time()))
    wait_for(lambda: loop.state == "FAULT")
    assert loop.fault.kind == "emcy" and loop.fault.axis == "B1" and "EMCY 0x5441" in loop.fault.message
    assert gw.status()["fault"]["kind"] == "emcy"
    wait_for(lambda: loop.job.paused_at is not None, loop=loop)
    assert loop.job.state == "faulted" and loop.job.paused_at["index"] < len(plan.q) - 1
    assert len(gw.master.links[2].emergencies) <= 32
    wait_for(lambda: not gw.master.links[2].emergencies)  # read and dropped as they come, 256 a cycle
    _, rows, events = record_of(gw)
    to_fault, to_rest = stop_times(events, injected)
    print(f"EMCY storm: FAULT after {to_fault * 1e3:.0f} ms, at rest after {to_rest * 1e3:.0f} ms")
    assert to_rest < STOP_BOUND_S
    assert_no_step_beyond_the_plan(cfg, rows, plan)
    assert_sliders_together(cfg, rows)
    assert fault_logged(caplog, "emcy")
    assert all(d.state.label == "OPERATION ENABLED" for d in drives)  # the drives never faulted
    resume_after_reset(gw)


def junk_frames(rng: random.Random, n: int):
    """`n` frames at random identifiers 0x001-0x07F (above NMT, below SYNC: unused by CANopen's
    predefined connection set, and the highest priorities a stranger could take), random data."""
    for _ in range(n):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
        yield can.Message(arbitration_id=rng.randrange(1, 0x80), data=data, is_extended_id=False)


def test_junk_frames_at_high_priority_identifiers_move_and_stop_nothing(cell):
    """A flood of 4000 frames at 0x001-0x07F mid-job and at idle: the job completes on its plan,
    no fault, and at idle no target changes."""
    cfg, _drives, gw = cell(**wide())
    loop = gw.loop
    plan = line_plan(cfg, loop.current_q(), Q1, 2.0)
    rng = random.Random(16)
    loop.start_job(Job("line", [plan], id=1))
    wait_for(lambda: loop.playback.u > 200)
    with third_bus(cfg) as bus:
        for i, frame in enumerate(junk_frames(rng, 2000)):
            bus.send(frame)
            if i % 100 == 99:
                time.sleep(0.01)
        wait_for(lambda: loop.state == "IDLE", JOB_BOUND_S, loop=loop)
        assert loop.job.state == "completed" and loop.fault is None
        time.sleep(0.2)
        held = loop.snapshot_now.cmd
        for i, frame in enumerate(junk_frames(rng, 2000)):
            bus.send(frame)
            if i % 100 == 99:
                time.sleep(0.01)
        time.sleep(0.3)
    assert loop.state == "IDLE" and loop.fault is None and loop.snapshot_now.cmd == held
    _, rows, _ = record_of(gw)
    assert_no_step_beyond_the_plan(cfg, rows, plan)
    assert_sliders_together(cfg, rows)


def test_an_nmt_stop_all_faults_the_cell_and_reset_recovers_every_node(cell, caplog):
    """0x000 is NMT: [0x02, 0x00] (stop all nodes) is a real command, not junk. Every drive goes to
    STOPPED and ignores its RPDOs, so it holds the last target it latched: the drives stop
    themselves where they were, off the gateway's stop ramp. The gateway faults (`heartbeat`: a
    node left OPERATIONAL) within a heartbeat period; reset reboots and reconfigures every node and
    resume rejoins the path and completes it."""
    caplog.set_level(logging.INFO, logger="gateway.rt.loop")
    cfg, drives, gw = cell(**wide())
    loop = gw.loop
    plan = line_plan(cfg, loop.current_q(), Q1, 2.0)
    loop.start_job(Job("line", [plan], id=1))
    wait_for(lambda: loop.playback.u > 200)
    with third_bus(cfg) as bus:
        injected = time.time()
        bus.send(can.Message(arbitration_id=0x000, data=[0x02, 0x00], is_extended_id=False))
    wait_for(lambda: loop.state == "FAULT")
    assert loop.fault.kind == "heartbeat"
    assert "left OPERATIONAL (heartbeat says STOPPED)" in loop.fault.message
    assert all(d.nmt_state == "STOPPED" for d in drives)
    wait_for(lambda: loop.job.paused_at is not None, loop=loop)
    _, rows, events = record_of(gw)
    to_fault, to_rest = stop_times(events, injected)
    print(f"NMT stop-all: FAULT after {to_fault * 1e3:.0f} ms, ramp ended after {to_rest * 1e3:.0f} ms")
    assert to_fault < cfg.gateway.heartbeat_ms / 1e3 + 1.0
    assert fault_logged(caplog, "heartbeat")
    result = gw.reset()
    assert sorted(result["recovered"]) == sorted(AXIS_NAMES) and result["state"] == "PAUSED"
    loop.resume()
    wait_for(lambda: loop.state == "IDLE", JOB_BOUND_S, loop=loop)
    assert loop.job.state == "completed" and loop.fault is None
    assert (np.abs(np.array(loop.current_q()) - Q1) <= np.array(loop.end_tol)).all()
    # in FAULT a node out of OPERATIONAL is streamed its last reported position, which it does
    # not take (no RPDO in STOPPED, none sent while it is reconfigured): every target it took is
    # in the other rows
    _, rows, _ = record_of(gw)
    assert_no_step_beyond_the_plan(cfg, rows, plan, taken=rows["state"] != STATES.index("FAULT"))


# -- delayed TPDOs -----------------------------------------------------------------------------------
def test_tpdos_delayed_within_the_supervision_window_do_not_fault(cell):
    """Every drive's TPDOs 10 ms (5 cycles) late for the whole job: the feedback and following-error
    windows hold it, the job completes."""
    cfg, drives, gw = cell(**wide())
    loop = gw.loop
    plan = line_plan(cfg, loop.current_q(), Q1, 2.0)
    loop.start_job(Job("line", [plan], id=1))
    wait_for(lambda: loop.playback.u > 100)
    for name in AXIS_NAMES:
        assert drives.control(f"delay {name} 10").startswith("ok")
    wait_for(lambda: loop.state == "IDLE", JOB_BOUND_S, loop=loop)
    assert loop.job.state == "completed" and loop.fault is None
    _, rows, _ = record_of(gw)
    assert_no_step_beyond_the_plan(cfg, rows, plan)
    assert_sliders_together(cfg, rows)


def test_tpdos_delayed_beyond_the_feedback_window_stop_the_cell(cell, caplog):
    """Y's TPDOs 500 ms late mid-job, more than feedback_loss_cycles (here 100 cycles, 200 ms): the
    gateway calls it lost feedback and stops every axis along the path; with the delay gone and the
    late frames drained, reset and resume complete the job."""
    caplog.set_level(logging.INFO, logger="gateway.rt.loop")
    cfg, drives, gw = cell(**wide(feedback_loss_cycles=100))
    loop = gw.loop
    plan = line_plan(cfg, loop.current_q(), Q1, 3.0)
    loop.start_job(Job("line", [plan], id=1))
    wait_for(lambda: loop.playback.u > 200)
    injected = time.time()
    assert drives.control("delay Y 500").startswith("ok")
    wait_for(lambda: loop.state == "FAULT")
    assert loop.fault.axis == "Y" and loop.fault.kind in ("feedback", "following_error"), loop.fault
    wait_for(lambda: loop.job.paused_at is not None, loop=loop)
    _, rows, events = record_of(gw)
    to_fault, to_rest = stop_times(events, injected)
    print(f"TPDO 500 ms late: FAULT after {to_fault * 1e3:.0f} ms, at rest after {to_rest * 1e3:.0f} ms")
    assert to_rest < STOP_BOUND_S
    assert_no_step_beyond_the_plan(cfg, rows, plan)
    assert_sliders_together(cfg, rows)
    assert fault_logged(caplog, loop.fault.kind)
    assert drives.control("delay Y 0").startswith("ok")
    time.sleep(0.7)  # the frames still delayed arrive (old positions of an axis at rest)
    resume_after_reset(gw)


# -- the daemon in its own process ------------------------------------------------------------------
RUN = ["cellgate.main", "run", "--sim-drives", "--config"]


def short_job(workdir: Path) -> str:
    """A 100 mm straight path from the home pose, a file in the config's directory (1.4 s of
    approach, 2.8 s of path)."""
    rows = "".join(f"{10.0 * k - 100:.1f},-150,0\n" for k in range(11))
    (workdir / "short.csv").write_text("x_mm,z_mm,alpha_deg\n" + rows)
    return "short.csv"


def path_head(source: Path, dest: Path, rows: int) -> Path:
    """dest: the path file `source` cut after its first `rows` rows (comments and header kept)."""
    lines = source.read_text().splitlines()
    comments = [ln for ln in lines if ln.startswith("#")]
    body = [ln for ln in lines if ln.strip() and not ln.startswith("#")]
    dest.write_text("\n".join([*comments, *body[: rows + 1]]) + "\n")  # header + rows
    return dest


def daemon_config(workdir: Path, path_rows: int | None = None) -> Path:
    """The demo's standalone cell (fresh port, virtual bus, record in workdir/runs) with wide
    supervision windows, as test_gateway_zenoh has them: a shared machine stalls the one-process
    cell for hundreds of ms, which would fault it before these tests inject anything.
    path_rows: the job's path is the standard path's first rows (150: about half of its minute)."""
    path = demo_config(load_config(), workdir)
    data = yaml.safe_load(path.read_text())
    if path_rows is not None:
        short = path_head(Path(data["trajectory"]["path"]), workdir / "short_path.csv", path_rows)
        data["trajectory"]["path"] = str(short)
    data["drives"]["sync_loss_periods"] = 500
    for axis in data["axes"].values():
        axis["following_error_window"] *= 5  # drives answering 100 ms late inflate it by speed x delay
    data["gateway"].update(
        feedback_loss_cycles=500, overrun_limit=500, heartbeat_timeout_ms=2000.0, enable_timeout_s=3.0
    )
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def wait_status(client: DaemonClient, done, timeout: float = 30.0, daemon=None):
    """The first published status for which `done(status)` holds."""
    deadline = time.monotonic() + timeout
    while not done(status := client.next_status(timeout=5.0)):
        assert daemon is None or daemon.poll() is None, f"the daemon exited ({daemon.returncode})"
        c = status.corrections
        assert time.monotonic() < deadline, (
            f"timed out in {status.state}, fault {status.fault}, corrections {c.get('applied')} applied, "
            f"refused {c.get('by_reason')}, last {c.get('last_reason')}"
        )
    return status


def assert_within_vmax(cfg, rows) -> None:
    """No commanded step beyond an axis's vmax in one cycle (+1 count): the plan's own bound."""
    cpu = np.array([cfg.axes[n].counts_per_unit for n in AXIS_NAMES])
    vmax = np.array([cfg.axes[n].vmax for n in AXIS_NAMES]) * cfg.cycle_s * cpu + 1
    assert (np.abs(np.diff(rows["cmd"].astype(np.int64), axis=0)).max(axis=0) <= vmax).all()


def hit_mid_job(tmp_path: Path, hit):
    """A daemon on daemon_config runs the standard job; 2 s in, at speed, `hit(daemon)`.
    Returns (config path, config, time of the hit, what hit returned)."""
    cfg_path = daemon_config(tmp_path)
    cfg = load_config(cfg_path)
    daemon = _spawn(tmp_path, "gateway", [*RUN, str(cfg_path)])
    try:
        with DaemonClient(cfg) as client:
            _wait_ready(client, daemon)
            client.command("start")
            wait_status(client, lambda s: s.state == "RUNNING" and s.job.progress > 0, daemon=daemon)
            time.sleep(2.0)
            at = time.time()
            out = hit(daemon)
    finally:
        _stop(daemon)
    return cfg_path, cfg, at, out


def assert_a_restart_runs_a_job(tmp_path: Path, cfg_path: Path, cfg) -> None:
    """A new daemon on the same config (same Zenoh port) reaches IDLE, runs a job and exits cleanly."""
    again = _spawn(tmp_path, "gateway-again", [*RUN, str(cfg_path)])
    try:
        with DaemonClient(cfg) as client:
            _wait_ready(client, again)
            job_id = client.command("start", path=short_job(tmp_path))["job"]
            done = wait_status(
                client, lambda s: s.job is not None and s.job.id == job_id and s.state != "RUNNING"
            )
            assert done.state == "IDLE" and done.job.state == "completed", (done.state, done.fault)
    finally:
        _stop(again)
    assert again.returncode == 0


def test_sigkill_mid_job_keeps_the_record_and_a_restart_runs_a_job(tmp_path):
    """SIGKILL of `cellgate run` 2 s into the standard job: nothing stops the motion in an orderly
    way (the simulated drives die with it; real drives' heartbeat consumers, 0x1016, see the gateway
    gone and fault). The record reads back, its last cycle within 0.6 s of the kill (a flush every
    record_flush_s); a new daemon on the same config (same Zenoh port) reaches IDLE and runs a job."""
    cfg_path, cfg, killed, _ = hit_mid_job(tmp_path, lambda daemon: (daemon.kill(), daemon.wait(10)))
    first = latest_record(tmp_path / "runs")
    _, rows, events = read_record(first)
    start = next(e for e in events if e["kind"] == "job_start")
    running = np.flatnonzero(rows["state"] == STATES.index("RUNNING"))
    last_wall = start["wall"] + rows["t_s"][-1] - rows["t_s"][running[0]]
    print(f"SIGKILL: the record's last cycle {1e3 * (killed - last_wall):.0f} ms before the kill")
    assert -0.05 < killed - last_wall < 0.6
    # the job's cycles up to the kill, by their time: a loaded machine skips cycles (one CI run
    # recorded 639 in 1.3 s of a 2 ms cycle), and a skipped cycle has no row
    ran_s = rows["t_s"][running[-1]] - rows["t_s"][running[0]]
    assert rows["state"][-1] == STATES.index("RUNNING") and ran_s > 1.4, ran_s
    assert (np.diff(rows["cycle"]) == 1).all()  # no row lost before the last flush
    assert not [e for e in events if e["kind"] == "job_end"]
    assert_within_vmax(cfg, rows)
    assert_a_restart_runs_a_job(tmp_path, cfg_path, cfg)
    assert latest_record(tmp_path / "runs") != first and read_record(first)[1].shape == rows.shape


def test_sigterm_mid_job_stops_along_the_path_exits_cleanly_and_a_restart_runs_a_job(tmp_path):
    """SIGTERM to `cellgate run` 2 s into the standard job, at speed: a controlled stop of every
    axis along the path (no step beyond vmax), the job aborted, the drives disabled, exit 0 with
    the record complete up to the end; a new daemon on the same config runs a job."""

    def sigterm(daemon) -> tuple[int, float]:
        daemon.send_signal(signal.SIGTERM)
        return daemon.wait(30), time.time()

    cfg_path, cfg, signalled, (status, exited) = hit_mid_job(tmp_path, sigterm)
    assert status == 0
    _, rows, events = read_record(latest_record(tmp_path / "runs"))
    kinds = [e["kind"] for e in events]
    assert kinds[-1] == "deactivated", kinds[-5:]
    assert next(e for e in events if e["kind"] == "job_end")["result"] == "aborted"
    assert_within_vmax(cfg, rows)
    moving = np.flatnonzero(np.abs(np.diff(rows["cmd"].astype(np.int64), axis=0)).max(axis=1) > 0)
    stopped = next(e for e in events if e["kind"] == "deactivated")["wall"]
    print(f"SIGTERM: at rest, disabled {stopped - signalled:.2f} s after it, exit {exited - signalled:.2f} s")
    assert len(moving) and moving[-1] < len(rows) - 2  # the targets came to rest before the loop ended
    assert_a_restart_runs_a_job(tmp_path, cfg_path, cfg)


def test_the_vision_service_killed_mid_job_stops_the_corrections_not_the_job(tmp_path):
    """The vision service (cellgate.demo.pose_feed: poses of the plant at 10 Hz on Zenoh, as a
    process) SIGKILLed once a correction has been made: the job and its final alignment complete
    on the estimate they have; no pose is fused and no correction made after the kill (nothing moves
    on data that no longer comes); the status and the record say that the vision went silent,
    correction.silence_s after its last pose."""
    cfg_path = daemon_config(tmp_path, path_rows=150)
    cfg = load_config(cfg_path)
    daemon = _spawn(tmp_path, "gateway", [*RUN, str(cfg_path)])
    feed = None
    try:
        with DaemonClient(cfg) as client:
            _wait_ready(client, daemon)
            feed = _spawn(tmp_path, "vision", ["cellgate.demo.pose_feed", "--config", str(cfg_path)])
            wait_status(client, lambda s: s.corrections["last_pose_at"] is not None, daemon=daemon)
            job_id = client.command("start")["job"]
            wait_status(client, lambda s: s.corrections["applied"] >= 1, timeout=90.0, daemon=daemon)
            feed.kill()
            feed.wait(10)
            killed = time.time()
            time.sleep(1.0)  # the poses on their way are in, and a status published after them
            after = client.next_status().corrections
            assert after["last_pose_at"] < killed
            end = _wait_job(client, job_id, 180.0, lambda _message: None)
    finally:
        if feed is not None:
            _stop(feed)
        _stop(daemon)
    c = end.corrections
    assert end.fault is None and end.job.state == "completed"
    assert c["final"]["state"] == "done", c["final"]
    assert (c["fused"], c["applied"]) == (after["fused"], after["applied"]) and c["silent"]
    _, rows, events = read_record(latest_record(tmp_path / "runs"))
    silent = [e for e in events if e["kind"] == "vision_silent"]
    assert len(silent) == 1 and silent[0]["job"] == job_id
    since_kill = silent[0]["wall"] - killed
    print(f"vision killed: vision_silent {since_kill:.2f} s after the kill")
    assert 0.0 < since_kill < cfg.correction.silence_s + 2.0
    assert not [e for e in events if e["kind"] == "correction" and e["wall"] > killed]
    assert_within_vmax(cfg, rows)


class LinkCutter:
    """A TCP relay on loopback between a Zenoh client and the daemon's endpoint: cut() closes
    every connection through it and refuses new ones until restore()."""

    def __init__(self, port: int):
        self.port_to = port
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.up = True
        self.sockets: list[socket.socket] = []
        threading.Thread(target=self._accept, name="link-relay", daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                near, _ = self.server.accept()
            except OSError:  # closed
                return
            try:
                if not self.up:
                    raise ConnectionRefusedError
                far = socket.create_connection(("127.0.0.1", self.port_to))
            except OSError:  # cut, or the daemon not listening yet: the client retries
                near.close()
                continue
            self.sockets += [near, far]
            for a, b in ((near, far), (far, near)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(a: socket.socket, b: socket.socket) -> None:
        with contextlib.suppress(OSError):
            while data := a.recv(65536):
                b.sendall(data)
        for end in (a, b):
            with contextlib.suppress(OSError):
                end.shutdown(socket.SHUT_RDWR)

    def cut(self) -> None:
        self.up = False
        for end in self.sockets:
            with contextlib.suppress(OSError):
                end.shutdown(socket.SHUT_RDWR)
        self.sockets = []

    def restore(self) -> None:
        self.up = True

    def close(self) -> None:
        """Ends the relay and its threads."""
        self.cut()
        with contextlib.suppress(OSError):
            self.server.shutdown(socket.SHUT_RDWR)  # wakes the accept (close alone does not)
        self.server.close()


def test_a_cut_zenoh_link_stops_no_job_and_no_command_crosses_it(tmp_path):
    """The operator's Zenoh link cut 1 s into a job for 2 s: the loop needs no Zenoh, the job goes on
    and completes; a pause sent during the cut gets no answer and is never run (not even once the
    link is back); after restore the client gets the status again within a few seconds."""
    cfg_path = daemon_config(tmp_path)
    cfg = load_config(cfg_path)
    link = LinkCutter(int(cfg.zenoh.endpoint.rsplit(":", 1)[1]))
    via = load_config(cfg_path, overrides={"zenoh": {"endpoint": f"tcp/127.0.0.1:{link.port}"}})
    job = short_job(tmp_path)
    daemon = _spawn(tmp_path, "gateway", [*RUN, str(cfg_path)])
    try:
        with DaemonClient(via) as client:
            _wait_ready(client, daemon)
            job_id = client.command("start", path=job)["job"]
            wait_status(client, lambda s: s.state == "RUNNING", daemon=daemon)
            time.sleep(1.0)
            link.cut()
            with pytest.raises(DaemonError, match="no answer"):
                client.command("pause", timeout=1.0)
            with pytest.raises(DaemonError, match="nothing published"):
                client.next_status(timeout=0.5)
            time.sleep(0.5)
            link.restore()
            restored = time.monotonic()
            back = wait_status(client, lambda s: True, timeout=20.0, daemon=daemon)
            print(f"Zenoh link restored: status again after {time.monotonic() - restored:.1f} s")
            done = wait_status(client, lambda s: s.job.id == job_id and s.state != "RUNNING", daemon=daemon)
            assert done.state == "IDLE" and done.job.state == "completed", (done.state, done.fault)
            assert back.job.id == job_id and client.command("status")["state"] == "IDLE"
    finally:
        _stop(daemon)
        link.close()
    assert daemon.returncode == 0
    _, _, events = read_record(latest_record(tmp_path / "runs"))
    states = [e["new"] for e in events if e["kind"] == "state"]
    assert "PAUSING" not in states and "FAULT" not in states
    assert not [e for e in events if e["kind"] == "command" and e["verb"] == "pause"]
