"""The gateway on python-can's virtual bus with the simulated drives in-process.

Real canopen master, real drive simulator, real PDO/SYNC/heartbeat/EMCY traffic, on the wall clock
(sleeping to each deadline, no spin, so the shared test machine is not loaded). Stand-in plans
of one to three seconds keep the file short. The drives' SYNC-loss and the gateway's
feedback-loss limits are relaxed so a stalled test machine does not fake a fault.
"""

from __future__ import annotations

import itertools
import threading
import time
from dataclasses import dataclass

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus

from drives.driveset import DriveSet
from gateway.config import AXIS_NAMES, load_config
from gateway.daemon import Gateway
from gateway.kinematics import PosePlatform
from gateway.master import Master, MasterError
from gateway.record import STATES, read_record
from gateway.rt.clock import MonotonicClock
from gateway.rt.loop import CommandError, Job

_channels = itertools.count()


@dataclass(frozen=True)
class LinePlan:
    """Stand-in for gateway.trajectory.Plan: a raised-cosine move between two axis vectors."""

    dt: float
    q: np.ndarray
    pose: np.ndarray

    @property
    def duration(self) -> float:
        return self.dt * (len(self.q) - 1)


def line_plan(cfg, q0, q1, seconds: float) -> LinePlan:
    """At least `seconds` long, and slow enough for 60% of every axis's vmax."""
    vmax = np.array([cfg.axes[n].vmax for n in AXIS_NAMES])
    seconds = max(seconds, float((np.pi / 2 * np.abs(np.asarray(q1) - q0) / (0.6 * vmax)).max()))
    n = round(seconds / cfg.cycle_s) + 1
    s = (1 - np.cos(np.linspace(0, np.pi, n))) / 2
    q = np.asarray(q0) + s[:, None] * (np.asarray(q1) - np.asarray(q0))
    return LinePlan(cfg.cycle_s, q, PosePlatform.from_config(cfg).forward(q))


def n_cycles(cfg, seconds: float) -> int:
    """Cycles (and plan samples, at the cycle's dt) in `seconds`."""
    return round(seconds / cfg.cycle_s)


def wait_for(predicate, timeout: float = 20.0, loop=None) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out; fault: {loop.fault if loop else None}"
        time.sleep(0.005)


@pytest.fixture
def cell(tmp_path):
    """(cfg, drives, gateway): enabled and holding, on a private virtual channel."""

    def make(kernel_sync: KernelSyncBus | None = None, drives_bus=VirtualBus, **overrides):
        """kernel_sync: the gateway's bus, timing SYNC as socketcan's broadcast manager does;
        drives_bus: the class of the drives' bus."""
        channel = f"gw-test-{next(_channels)}"
        over = {
            # 4 ms, not the cell's 2: in one process with the loop, five simulated drives need about
            # 0.6 ms a SYNC on the 2-core CI machine, the loop 1-1.5 ms; at 2 ms they fell 100 SYNCs
            # behind (their TPDOs say which SYNC they answer: feedback lost, rightly)
            "cycle_ms": 4.0,
            "can": {"channel": channel},
            "gateway": {"record_dir": str(tmp_path), "feedback_loss_cycles": 100},
            "drives": {"sync_loss_periods": 100},
            **overrides,
        }
        cfg = load_config(overrides=over)
        drives = DriveSet(cfg, drives_bus(channel=channel)).start()
        gw = Gateway(
            cfg,
            bus=kernel_sync.open(channel) if kernel_sync else can.Bus(interface="virtual", channel=channel),
            clock=MonotonicClock(spin_ns=0),
            record_dir=tmp_path,
        )
        made.append((drives, gw))  # before enabling: a cell that fails to enable is closed too
        gw.configure()
        if kernel_sync:
            gw.master.start_kernel_sync(cfg.cycle_s)  # as activate() does on socketcan
        gw.activate()
        return cfg, drives, gw

    made: list = []
    yield make
    for drives, gw in made:
        gw.close()
        drives.stop()


# Axis start (home = 0 counts) to a point inside every limit.
Q1 = np.array([20.0, 5.0, 10.0, 8.0, 0.5])


def test_boot_timeout_names_every_missing_node():
    cfg = load_config(overrides={"can": {"channel": "gw-nobody"}, "gateway": {"boot_timeout_s": 0.2}})
    master = Master(cfg).open()
    try:
        with pytest.raises(
            MasterError, match=r"node 1 \(X\), node 2 \(Y\), node 3 \(B1\), node 4 \(B2\), node 5 \(C\)"
        ):
            master.boot()
    finally:
        master.close()


def test_enable_holds_every_axis_and_configures_drives(cell):
    cfg, drives, gw = cell()
    assert gw.loop.state == "IDLE"
    for name in AXIS_NAMES:
        d = drives[name]
        assert d.state.label == "OPERATION ENABLED"
        assert d.mode == 8
    assert gw.master.links[0].node.sdo[0x6065].raw == round(
        cfg.axes["X"].following_error_window * cfg.axes["X"].counts_per_unit
    )
    assert gw.master.links[2].node.sdo[0x607D][2].raw == round(
        cfg.axes["B1"].max * cfg.axes["B1"].counts_per_unit
    )


def test_the_loop_thread_reads_the_bus_in_the_cyclic_phase(cell):
    _cfg, _drives, gw = cell()
    master = gw.master
    assert master.network.notifier is None  # no receive thread competes with the loop for the GIL
    readers: set[str] = set()
    for pdo_map in master.links[0].node.tpdo.map.values():
        if pdo_map.enabled:
            pdo_map.add_callback(lambda _map: readers.add(threading.current_thread().name))
    time.sleep(0.2)
    # TPDOs dispatched before the next SYNC is produced: each is counted to the SYNC it answered
    assert readers == {"rt-loop"}
    gw.deactivate()
    assert master.network.notifier is not None  # boot and SDO outside the cyclic phase


def test_job_ends_at_plan_end_and_record_stays_within_limits(cell):
    cfg, _drives, gw = cell()
    loop = gw.loop
    q0 = np.array(loop.current_q())
    plan = line_plan(cfg, q0, Q1, 1.5)
    loop.start_job(Job("line", [plan], id=1))
    wait_for(lambda: loop.state == "IDLE", loop=loop)
    assert loop.job.state == "completed"
    tol = np.array(loop.end_tol)
    assert (np.abs(np.array(loop.current_q()) - Q1) <= tol).all()  # stated tolerance: end_tolerance x window
    loop.flush_events()  # the job_end event is on its way to the writer thread
    gw.record.flush()
    header, rows, events = read_record(gw.record.path)
    cpu = np.array(header["counts_per_unit"])
    q_cmd = rows["cmd"] / cpu
    lower = np.array([cfg.axes[n].min for n in AXIS_NAMES])
    upper = np.array([cfg.axes[n].max for n in AXIS_NAMES])
    assert ((q_cmd >= lower - 1e-9) & (q_cmd <= upper + 1e-9)).all()
    running = rows["state"] == STATES.index("RUNNING")
    assert running.sum() >= len(plan.q) - 2
    assert np.abs(rows["ferr"][running]).max(axis=0).tolist() <= [
        cfg.axes[n].following_error_window for n in AXIS_NAMES
    ]
    assert [e["result"] for e in events if e["kind"] == "job_end"] == ["completed"]


def test_pause_stops_on_the_path_and_resume_completes(cell):
    cfg, _drives, gw = cell()
    loop = gw.loop
    plan = line_plan(cfg, loop.current_q(), Q1, 2.0)
    loop.start_job(Job("line", [plan], id=1))
    wait_for(lambda: loop.playback.u > n_cycles(cfg, 0.6))
    loop.pause()
    wait_for(lambda: loop.state == "PAUSED")
    at = loop.job.paused_at
    assert n_cycles(cfg, 0.6) < at["index"] < len(plan.q) - 1
    paused_q = np.array([at["axes"][n] for n in AXIS_NAMES])
    assert np.allclose(
        plan.q[int(at["index"])], paused_q, atol=np.abs(np.diff(plan.q, axis=0)).max()
    )  # on the path
    time.sleep(0.5)  # the drives settle on the held target (their loops overshoot a little)
    assert (np.abs(np.array(loop.current_q()) - paused_q) <= np.array(loop.end_tol)).all()
    loop.resume()
    wait_for(lambda: loop.state == "IDLE", loop=loop)
    assert loop.job.state == "completed"


def test_bad_commands_change_nothing(cell):
    _cfg, _drives, gw = cell()
    loop = gw.loop
    for bad in (loop.pause, loop.resume, loop.abort, loop.clear_fault):
        with pytest.raises(CommandError, match="in state IDLE"):
            bad()
    assert loop.state == "IDLE" and loop.job is None and loop.playback is None


def test_emcy_stops_job_with_cause_and_resume_after_reset_completes(cell):
    cfg, drives, gw = cell()
    loop = gw.loop
    plan = line_plan(cfg, loop.current_q(), Q1, 2.0)
    loop.start_job(Job("line", [plan], id=1))
    wait_for(lambda: loop.playback.u > n_cycles(cfg, 0.4))
    drives["B1"].write(0x2000, 4, 0x5441)  # inject a fault: the drive sends EMCY and goes to FAULT
    wait_for(lambda: loop.state == "FAULT")
    assert loop.fault.axis == "B1" and loop.fault.kind in ("emcy", "drive_fault")
    assert "0x5441" in loop.fault.message or "FAULT" in loop.fault.message
    wait_for(lambda: loop.job.paused_at is not None)
    assert loop.job.state == "faulted"
    paused = loop.job.paused_at["index"]
    assert n_cycles(cfg, 0.4) < paused < len(plan.q) - 1
    result = gw.reset()
    assert result["re_enabled"] == ["B1"] and loop.state == "PAUSED"
    loop.resume()
    wait_for(lambda: loop.state == "IDLE", loop=loop)
    assert loop.job.state == "completed"
    assert (np.abs(np.array(loop.current_q()) - Q1) <= np.array(loop.end_tol)).all()


def test_silenced_drive_stops_all_axes_within_heartbeat_timeout(cell):
    cfg, drives, gw = cell()
    loop = gw.loop
    plan = line_plan(cfg, loop.current_q(), Q1, 3.0)
    loop.start_job(Job("line", [plan], id=1))
    wait_for(lambda: loop.playback.u > n_cycles(cfg, 0.2))
    last_hb = gw.master.links[1].heartbeat_ns
    drives["Y"].silence(True)
    wait_for(lambda: loop.state == "FAULT")
    detected = time.monotonic_ns()
    # a silent node is caught by its missing TPDOs (feedback_loss_cycles) or its heartbeat, first wins
    assert loop.fault.kind in ("heartbeat", "feedback") and loop.fault.axis == "Y", loop.fault.message
    # heartbeat timeout, plus one heartbeat period (the silence starts up to one period after the last
    # beat) and a few stepped cycles of margin
    assert (detected - last_hb) / 1e6 < cfg.gateway.heartbeat_timeout_ms + cfg.gateway.heartbeat_ms + 50
    wait_for(lambda: loop.playback is None or loop.playback.stopped)
    with pytest.raises(MasterError):
        gw.reset()  # the node is still silent: reset fails, the fault stays
    assert loop.state == "FAULT"
    drives["Y"].silence(False)
    gw.reset()
    assert loop.state == "PAUSED"
    loop.resume()
    wait_for(lambda: loop.state == "IDLE", loop=loop)
    assert loop.job.state == "completed"


def test_reset_refuses_while_a_drive_sends_heartbeats_but_no_position_feedback(cell):
    _cfg, drives, gw = cell(gateway={"feedback_loss_cycles": 20, "heartbeat_timeout_ms": 300.0})
    loop = gw.loop
    assert drives.control("drop 4 all").startswith("ok")  # B2: heartbeat on, TPDOs dropped
    wait_for(lambda: loop.state == "FAULT")
    assert loop.fault.kind == "feedback" and loop.fault.axis == "B2"
    with pytest.raises(MasterError, match=r"no position feedback from node 4 \(B2\)"):
        gw.reset()
    assert loop.state == "FAULT"
    assert drives.control("drop 4 off").startswith("ok")
    assert gw.reset()["state"] == "IDLE"


def test_lean_pdo_layout_enables_and_completes_a_job(cell):
    # lean: target alone every SYNC, the controlword only on change, the statusword event-driven
    cfg, drives, gw = cell(gateway={"pdo_layout": "lean", "feedback_loss_cycles": 100})
    loop = gw.loop
    assert drives["X"].node.tpdo[2].trans_type == 255 and drives["X"].node.tpdo[1].map[0].index == 0x6064
    plan = line_plan(cfg, loop.current_q(), Q1, 1.0)
    loop.start_job(Job("line", [plan], id=1))
    wait_for(lambda: loop.state == "IDLE", loop=loop)
    assert loop.job.state == "completed"
    assert (np.abs(np.array(loop.current_q()) - Q1) <= np.array(loop.end_tol)).all()
    assert loop.fault is None


def test_following_error_beyond_gateway_window_faults(cell):
    cfg, _drives, gw = cell()
    loop = gw.loop
    loop.supervisor.window[0] = 0.05  # gateway window for X only: the drive's own window is larger
    plan = line_plan(cfg, loop.current_q(), Q1, 1.0)
    loop.start_job(Job("line", [plan], id=1))
    wait_for(lambda: loop.state == "FAULT")
    assert loop.fault.kind == "following_error" and loop.fault.axis == "X"


def test_limit_about_to_be_crossed_stops_before_the_drive_sees_it(cell):
    y = load_config().axes["Y"].model_dump()
    cfg, drives, gw = cell(axes={"Y": {**y, "max": 6.0}})  # a short travel, so the test is short
    loop = gw.loop
    beyond = Q1.copy()
    beyond[1] = cfg.axes["Y"].max + 5.0
    plan = line_plan(cfg, loop.current_q(), beyond, 3.0)
    loop.start_job(Job("over", [plan], id=1))
    wait_for(lambda: loop.state == "FAULT")
    assert loop.fault.kind == "limit" and loop.fault.axis == "Y"
    wait_for(lambda: loop.playback is None or loop.playback.stopped)
    gw.record.flush()
    _, rows, _ = read_record(gw.record.path)
    y_max_counts = cfg.axes["Y"].max * cfg.axes["Y"].counts_per_unit
    assert rows["cmd"][:, 1].max() <= y_max_counts
    assert drives["Y"].state.label == "OPERATION ENABLED"  # the drive never saw a bad target


def test_replanned_plan_is_swapped_in_at_its_index_without_a_step(cell):
    cfg, _, gw = cell()
    loop = gw.loop
    plan = line_plan(cfg, loop.current_q(), Q1, 2.0)
    loop.start_job(Job("line", [plan], id=1))
    wait_for(lambda: loop.playback.u > n_cycles(cfg, 0.2))
    old = loop.playback
    index = int(old.u) + 40
    rest = plan.q[index:].copy()
    rest[:, 0] += np.linspace(0.0, 0.5, len(rest))  # a correction blended in from the swap point
    new_plan = LinePlan(cfg.cycle_s, rest, PosePlatform.from_config(cfg).forward(rest))
    assert loop.offer_replan(old, new_plan, index, [0.5, 0, 0, 0, 0, 0])
    wait_for(lambda: loop.playback is not old, loop=loop)
    assert loop.correction == [0.5, 0, 0, 0, 0, 0]
    wait_for(lambda: loop.state == "IDLE", loop=loop)
    gw.record.flush()
    _, rows, _ = read_record(gw.record.path)
    x = rows["cmd"][:, 0] / cfg.axes["X"].counts_per_unit
    assert np.abs(np.diff(x)).max() <= cfg.axes["X"].vmax * cfg.cycle_s  # no step at the swap
    assert abs(loop.current_q()[0] - (Q1[0] + 0.5)) <= loop.end_tol[0]
    assert not loop.offer_replan(old, new_plan, index, [0.0] * 6)  # a stale plan is refused


class StallingClock(MonotonicClock):
    """The wall clock, stalling the loop thread once when the loop reaches `at_cycle` (as a
    scheduler or a page fault would), after it wrote that cycle's RPDOs: it wakes `stall_s` after
    its next deadline. (Sleeping `stall_s` before the nap made the stall that cycle's spare time
    shorter: 1 ms of 3 at 2 ms, and the record could not show it.)"""

    def __init__(self, loop_cycle, at_cycle: int, stall_s: float):
        super().__init__(spin_ns=0)
        self.loop_cycle, self.at_cycle, self.stall_s = loop_cycle, at_cycle, stall_s

    def nap_until(self, t_ns: int) -> None:
        if self.loop_cycle() == self.at_cycle:
            t_ns += round(self.stall_s * 1e9)
        super().nap_until(t_ns)


def fast_line(cfg, q0, share: float, seconds: float) -> LinePlan:
    """Every axis at `share` of its vmax for most of `seconds` (cosine ramps of 1 s at both ends)."""
    vmax = np.array([cfg.axes[n].vmax for n in AXIS_NAMES])
    dt = cfg.cycle_s
    t = np.arange(0.0, seconds + dt / 2, dt)
    ramp = 1.0
    v = np.minimum(1.0, np.minimum(t, seconds - t) / ramp)
    v = share * vmax * (0.5 - 0.5 * np.cos(np.pi * v))[:, None]
    q = np.asarray(q0) + np.cumsum(v * dt, axis=0) - v[0] * dt
    q[:, 4] = np.asarray(q0)[4] - (q[:, 4] - q0[4])  # C towards its negative side stays inside +-20 deg
    return LinePlan(dt, q, PosePlatform.from_config(cfg).forward(q))


def wide_windows() -> dict:
    """Following windows 50x the default's: on a loaded test machine the in-process drives answer
    TPDOs tens of cycles late at times, which the gateway's supervision would rightly call a fault."""
    return {
        n: {"following_error_window": 50 * a.following_error_window} for n, a in load_config().axes.items()
    }


def stalled_fast_line(cfg, loop, after_cycles: int, stall_s: float) -> LinePlan:
    """Start a job of every axis at 0.9 vmax for 3 s, with the loop thread stalled for `stall_s`
    once, `after_cycles` cycles into it (StallingClock); returns the plan."""
    loop.clock = StallingClock(lambda: loop.cycle, loop.cycle + after_cycles, stall_s)
    plan = fast_line(cfg, loop.current_q(), 0.9, 3.0)
    loop.start_job(Job("fast", [plan], id=1))
    return plan


def stall_cell(cell, kernel_sync: KernelSyncBus | None = None, cycle_ms: float | None = None, **gateway):
    """A cell that only the drives' step check (their default 1.5 vmax, EMCY 0x8400) and `gateway`'s
    overrides can fault: the gateway's feedback, overrun and heartbeat supervision opened wide."""
    return cell(
        kernel_sync=kernel_sync,
        **({} if cycle_ms is None else {"cycle_ms": cycle_ms}),
        drives={"sync_loss_periods": 500, "step_tolerance": 1.5},
        gateway={"feedback_loss_cycles": 1000, "overrun_limit": 1000, "heartbeat_timeout_ms": 3000.0}
        | gateway,
        axes=wide_windows(),
    )


@pytest.mark.parametrize("cycles", [0.0, 1.5, 5.0])
def test_a_stalled_loop_at_09_vmax_never_faults_a_drive(cell, cycles):
    cfg, _drives, gw = stall_cell(cell, stall_limit_ms=2000.0)
    loop = gw.loop
    stalled_fast_line(cfg, loop, n_cycles(cfg, 1.5), cycles * cfg.cycle_s)  # at full speed
    wait_for(lambda: loop.state in ("IDLE", "FAULT"), loop=loop)
    assert loop.fault is None and loop.job.state == "completed"
    assert all(link.state == "OPERATION ENABLED" for link in gw.master.links)
    gw.record.flush()
    _, rows, _ = read_record(gw.record.path)
    # the record shows the stall, to within a cycle (the loop resumes on its cycle grid, and one CI
    # run recorded 2.17 ms of a 3 ms stall): a SYNC that late, or cycle slots skipped
    late_ms = rows["jitter_us"].max() / 1e3 + 1e3 * (np.diff(rows["t_s"]).max() - cfg.cycle_s)
    assert late_ms >= 0.8 * max(0.0, cycles - 1) * cfg.cycle_ms, late_ms


class KernelSyncBus:
    """The gateway's bus with the SYNC timed outside the loop, as socketcan's broadcast manager
    times it: python-can's periodic send on a virtual bus that hands the gateway its own frames
    back, stamped when they were sent (socketcan's loopback). `stall(cob_id, due, seconds)` stops
    the loop thread inside its write of RPDOs, just before the first frame `cob_id` sent once
    `due()` is true, so the SYNCs of the stall go out between one drive's target and the next
    (issue 11's candump)."""

    def __init__(self) -> None:
        self.armed: tuple | None = None
        self.straddled = 0

    def open(self, channel: str) -> can.BusABC:
        outer = self

        class Bus(VirtualBus):
            def send(self, msg, timeout=None):
                armed = outer.armed
                if armed is not None and msg.arbitration_id == armed[0] and armed[1]():
                    outer.armed = None
                    time.sleep(armed[2])
                    outer.straddled += 1
                super().send(msg, timeout)

        return Bus(channel=channel, receive_own_messages=True)

    def stall(self, cob_id: int, due, seconds: float) -> None:
        self.armed = (cob_id, due, seconds)


@pytest.mark.parametrize("extrapolation_ms", [50.0, 0.0])
@pytest.mark.parametrize("cycles", [1.5, 5.0])
def test_rpdos_straddling_kernel_timed_syncs_never_give_a_drive_a_double_step(cell, cycles, extrapolation_ms):
    """The loop stalled between node 3's and node 4's RPDO for 1.5 and 5 cycles while the SYNC
    keeps its own time, every axis at 0.9 vmax: nodes 4 and 5 must not latch two plan steps at the
    next SYNC (1.8 vmax, the drives' 0x8400 at their 1.5 tolerance). With set-point extrapolation
    (the default) the drives bridge the SYNCs they got no set-point for, a late one included, and
    the plan keeps to the SYNCs; without it the loop repeats the targets until they made a SYNC.
    The SYNC thread is an ordinary Python thread, which a loaded machine delays: the enable
    sequence, which waits for SYNCs, gets 3 s (one run in 12 missed 0.5 s beside the soak)."""
    kernel = KernelSyncBus()
    # sync_source loop: activate() leaves the SYNC to the one make() started
    cfg, drives, gw = stall_cell(
        cell,
        kernel,
        stall_limit_ms=2000.0,
        sync_source="loop",
        enable_timeout_s=3.0,
        setpoint_extrapolation_ms=extrapolation_ms,
    )
    loop = gw.loop
    assert gw.sync_source == "kernel (socketcan BCM)"
    assert loop.bridge == (cfg.extrapolation_cycles if extrapolation_ms else 0) and loop.bridge != 1
    at = loop.cycle + n_cycles(cfg, 1.5)  # at full speed
    kernel.stall(gw.master.links[3].target_pdo.cob_id, lambda: loop.cycle >= at, cycles * cfg.cycle_s)
    plan = fast_line(cfg, loop.current_q(), 0.9, 3.0)
    loop.start_job(Job("fast", [plan], id=1))
    wait_for(lambda: loop.state in ("IDLE", "FAULT"), loop=loop)
    assert kernel.straddled == 1, (loop.fault, loop.cycle, at)
    assert loop.fault is None and loop.job.state == "completed", loop.fault
    assert all(link.state == "OPERATION ENABLED" for link in gw.master.links)
    gw.record.flush()
    _, rows, _ = read_record(gw.record.path)
    assert rows["held"].sum() >= 1, "the straddled SYNC left no held cycle"
    if extrapolation_ms:
        assert drives["B2"].bridged_syncs >= 1 and drives["C"].bridged_syncs >= 1
    cpu = np.array([cfg.axes[n].counts_per_unit for n in AXIS_NAMES])
    vmax = np.array([cfg.axes[n].vmax for n in AXIS_NAMES])
    # per SYNC: with extrapolation, a cycle after bridged SYNCs steps over them (their number is in
    # the record); without, the plan steps once a cycle
    syncs = np.diff(rows["sync"].astype(np.int64))[:, None]
    step = np.abs(np.diff(rows["cmd"], axis=0)) / cpu
    # no SYNC since the last cycle (the SYNC itself late): the same targets for it again
    assert (syncs >= 0).all() and (step[syncs[:, 0] == 0] == 0).all()
    if extrapolation_ms:
        step /= np.maximum(syncs, 1)
    assert (step <= vmax * cfg.cycle_s + 2 / cpu).all(), step.max(axis=0) / (vmax * cfg.cycle_s)


def test_a_gap_beyond_the_extrapolation_limit_in_a_straddled_write_never_gives_a_double_step(cell):
    """Set-point extrapolation, kernel-timed SYNC, every axis at 0.9 vmax: the loop stalled for 25
    SYNCs between node 3's and node 4's RPDO (the drives go on for 12 SYNCs, then hold, and the plan
    holds with them), then, a few cycles on, for 2.5 more. Each drive must end the gap where the
    plan's count of held SYNCs puts it, whichever way the timing falls (one machine: several ways):
    - nodes 4 and 5 got the straddled set-point only with the next cycle's, which superseded it: the
      plan counts from the set-point before it (counted from the late write: two steps, 0x8400);
    - they got it 25 SYNCs late, before a SYNC: held where its extrapolation would end, as the plan
      counts it (held where the older one's ended: two steps);
    - the velocity across the gap is the plan's over the SYNCs it advanced (over all 25 it was
      half, and the extrapolation over the second stall fell behind the plan)."""
    kernel = KernelSyncBus()
    cfg, _drives, gw = stall_cell(
        cell, kernel, stall_limit_ms=2000.0, sync_source="loop", setpoint_extrapolation_ms=50.0
    )
    loop = gw.loop
    assert loop.bridge == 12
    at = loop.cycle + n_cycles(cfg, 1.5)  # at full speed
    cob_id = gw.master.links[3].target_pdo.cob_id
    kernel.stall(cob_id, lambda: loop.cycle >= at, 25 * cfg.cycle_s)
    loop.start_job(Job("fast", [fast_line(cfg, loop.current_q(), 0.9, 3.0)], id=1))
    wait_for(lambda: kernel.straddled == 1, loop=loop)
    again = loop.cycle + 3
    kernel.stall(cob_id, lambda: loop.cycle >= again, 2.5 * cfg.cycle_s)
    wait_for(lambda: loop.state in ("IDLE", "FAULT"), loop=loop)
    assert kernel.straddled == 2, (loop.fault, loop.cycle)
    assert loop.fault is None and loop.job.state == "completed", loop.fault


def test_a_stall_beyond_the_stall_limit_stops_every_axis_along_the_path(cell):
    """The loop stalled for 0.4 s at 0.9 vmax, more than gateway.stall_limit_ms (250 ms): FAULT
    `stall` (the gateway's controlled stop along the path, not a drive's fault), the job paused at a
    recorded index; reset and resume complete it."""
    cfg, _drives, gw = stall_cell(cell)
    loop = gw.loop
    plan = stalled_fast_line(cfg, loop, n_cycles(cfg, 1.5), 0.4)
    wait_for(lambda: loop.state == "FAULT", loop=loop)
    assert loop.fault.kind == "stall" and "stall_limit_ms 250" in loop.fault.message, loop.fault
    wait_for(lambda: loop.job.paused_at is not None, loop=loop)
    assert loop.job.state == "faulted" and loop.job.paused_at["index"] < len(plan.q) - 1
    assert all(link.state == "OPERATION ENABLED" for link in gw.master.links)  # no drive faulted
    assert gw.reset()["state"] == "PAUSED"
    loop.resume()
    wait_for(lambda: loop.state == "IDLE", 60.0, loop=loop)
    assert loop.job.state == "completed" and loop.fault is None


@pytest.mark.parametrize("faulted", ["B1", "B2"])
def test_a_faulted_slider_stops_its_partner_at_the_planned_pitch(cell, faulted):
    """B1 and B2 drive one scissor: a fault of either one must not let the other run on and tilt
    the platform. Both move in parallel at 0.9 vmax (a constant planned difference); through the
    fault and both stops, their actual difference stays within 0.5 mm of the plan's."""
    cfg, drives, gw = cell(axes=wide_windows())
    loop = gw.loop
    plan = fast_line(cfg, loop.current_q(), 0.9, 3.0)
    loop.start_job(Job("fast", [plan], id=1))
    wait_for(lambda: loop.playback.u > n_cycles(cfg, 1.8))  # at full speed
    drives[faulted].write(0x2000, 4, 0x5441)  # the drive faults and brakes on its own ramp
    wait_for(lambda: loop.state == "FAULT")
    wait_for(lambda: loop.playback is None or loop.playback.stopped)
    time.sleep(0.5)  # both at rest
    gw.record.flush()
    _, rows, _ = read_record(gw.record.path)
    cpu = cfg.axes["B1"].counts_per_unit
    diff = (rows["actual"][:, 2] - rows["actual"][:, 3]) / cpu
    planned = plan.q[0, 2] - plan.q[0, 3]
    assert np.abs(diff - planned).max() <= 0.5, np.abs(diff - planned).max()


def _following_error_at_speed(cell, tpdo_delay_ms: int) -> np.ndarray:
    """Median following error per axis, in steps of the plan, over the constant-speed part of a
    line at 0.9 vmax, with every drive's TPDOs sent `tpdo_delay_ms` after their SYNC."""
    cfg, drives, gw = cell(cycle_ms=8.0, axes=wide_windows())
    for drive in drives:
        drive.write(0x2000, 2, tpdo_delay_ms)
    loop = gw.loop
    plan = fast_line(cfg, loop.current_q(), 0.9, 3.0)
    loop.start_job(Job("fast", [plan], id=1))
    wait_for(lambda: loop.state in ("IDLE", "FAULT"), 30.0, loop=loop)
    assert loop.fault is None and loop.job.state == "completed", loop.fault
    gw.record.flush()
    _, rows, _ = read_record(gw.record.path)
    vmax = np.array([cfg.axes[n].vmax for n in AXIS_NAMES])
    cmd = rows["cmd"].astype(float)
    speed = np.abs(np.diff(cmd, axis=0)) / np.array([cfg.axes[n].counts_per_unit for n in AXIS_NAMES])
    cruising = (speed > 0.89 * vmax * cfg.cycle_s).all(axis=1)
    assert cruising.sum() > n_cycles(cfg, 0.5)
    return np.median(np.abs(rows["ferr"][1:][cruising]), axis=0) / (0.9 * vmax * cfg.cycle_s)


def test_a_tpdo_read_after_the_loop_sent_the_next_sync_counts_to_its_own(cell):
    """The loop sends SYNC itself and reads the bus half a cycle before it: a TPDO that comes after
    that read and before the next SYNC (here sent 3 ms after the drives handled their SYNC, in an
    8 ms cycle) is dispatched after the loop counted that SYNC. Its receive stamp says it answers
    the one before: the following error at speed is the same as with TPDOs in time (measured
    against the next, it was a step more on the axes whose TPDOs came after the read)."""
    in_time = _following_error_at_speed(cell, 0)
    late = _following_error_at_speed(cell, 3)
    assert (np.abs(late - in_time) < 0.3).all(), (late, in_time)


class LateDrivesBus(VirtualBus):
    """The drives' bus, handing them each frame `late_s` after it was sent while `late_s` is set:
    a simulator process that stays that far behind the bus (inside UML: 1-7 cycles, for seconds)."""

    late_s = 0.0

    def _recv_internal(self, timeout):
        msg, filtered = super()._recv_internal(timeout)
        if msg is not None and self.late_s:
            time.sleep(max(0.0, msg.timestamp + self.late_s - time.time()))
        return msg, filtered


def test_a_drive_answering_cycles_late_is_not_read_as_a_following_error(cell):
    """The drives handle every frame 5 cycles late for 0.4 s at 0.9 vmax (their motion, SYNC by SYNC,
    unchanged). TPDOs that name no SYNC, taken for the answers to the newest one, read 5 cycles of
    motion off (X: 2.5 mm against its 2 mm window); outside the synchronous window the drives send
    none, and the gateway measures against the SYNCs it has answers to. The job completes."""
    cfg, drives, gw = cell(cycle_ms=8.0, drives_bus=LateDrivesBus)
    loop = gw.loop
    plan = fast_line(cfg, loop.current_q(), 0.9, 3.0)
    loop.start_job(Job("fast", [plan], id=1))
    wait_for(lambda: loop.playback.u > n_cycles(cfg, 1.2), loop=loop)  # at full speed
    drives.bus.late_s = 5 * cfg.cycle_s
    time.sleep(0.4)
    drives.bus.late_s = 0.0
    wait_for(lambda: loop.state in ("IDLE", "FAULT"), loop=loop)
    assert loop.fault is None and loop.job.state == "completed", loop.fault
    assert all(d.window_syncs >= 20 for d in drives), [d.window_syncs for d in drives]


@pytest.mark.parametrize("cycles", [1.5, 5.0])
def test_syncs_the_loop_wrote_nothing_for_are_measured_against_the_target_the_drives_held(cell, cycles):
    """The loop stalled for 1.5 and 5 cycles at 0.9 vmax while the kernel keeps sending SYNC, at
    the 8 ms cycle of UML: the drives hold the last target over the SYNCs of the stall, and the
    following error of the TPDOs answering them is measured against that target (measured against
    the ring's older slot, X was 3.06 mm off its 2 mm window after a 5-cycle stall inside UML)."""
    kernel = KernelSyncBus()
    cfg, _drives, gw = stall_cell(cell, kernel, cycle_ms=8.0, stall_limit_ms=2000.0, sync_source="loop")
    loop = gw.loop
    stalled_fast_line(cfg, loop, 200, cycles * cfg.cycle_s)  # at full speed
    wait_for(lambda: loop.state in ("IDLE", "FAULT"), loop=loop)
    assert loop.fault is None and loop.job.state == "completed", loop.fault
    gw.record.flush()
    _, rows, _ = read_record(gw.record.path)
    vmax = np.array([cfg.axes[n].vmax for n in AXIS_NAMES])
    steps = np.abs(rows["ferr"]).max(axis=0) / (vmax * cfg.cycle_s)
    # the drive's own lag (about a step at speed) and what it covers braking and catching up over the
    # SYNCs of the stall; measured against a target 8 SYNCs old it was 6.4 steps after 1.5 cycles
    assert (steps < 1.5 + 0.9 * cycles).all(), steps
    # the stamps of the positions (what a camera frame is matched to) never go back in time: a SYNC
    # read back in the stall's backlog is stamped a period before the next, not with an older slot
    n = loop.cycle
    stamps = [loop.actual_history[k % len(loop.actual_history)][0] for k in range(n - 400, n)]
    assert (np.diff(stamps) >= 0).all(), np.diff(stamps).min()
