"""The loop's sequencing on the stepped clock, cycle by cycle: start, a correction swapped in, pause,
resume, abort, a move, a second start and a fault, with every cycle's targets checked exactly.

The real Gateway (master, RtLoop, run record) and the simulated drives on python-can's virtual bus,
on a SteppedClock: the drives answer every SYNC before the loop goes on, and every action is taken
in the loop thread from the clock's tick at a fixed cycle of its job, as a worker thread's command
would be drained at a cycle's start. Each recorded cycle's targets must be the playing plan's
sample at the recorded index, rounded to counts; the index must advance by exactly one sample per
cycle at full rate and ramp smoothly through every stop and start.
"""

from __future__ import annotations

import itertools
import time

import can
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellgate.demo.simtime import FEEDBACK_WAIT_S
from drives.driveset import DriveSet
from gateway.config import AXIS_NAMES, load_config
from gateway.daemon import Gateway
from gateway.messaging.gateway import StartRequest
from gateway.record import STATES, read_record
from gateway.rt.clock import SteppedClock
from gateway.supervision import Fault
from gateway.trajectory import plan_path, replan
from gateway.trajectory.path import homogeneous

_channels = itertools.count()
NUDGE = homogeneous(Rotation.from_euler("z", 0.05, degrees=True), [0.0, 1.0, 0.5])
"""The correction swapped in: 1 mm in Y, 0.5 mm in Z, 0.05 deg of yaw, in frame A."""


class Script:
    """Actions at fixed cycles of each job, run in the loop thread from the stepped clock's tick;
    it notes the playback that made every cycle's targets."""

    def __init__(self, gw: Gateway, actions: dict[int, object]):
        self.gw, self.actions = gw, actions
        self.job = None
        self.start = 0
        self.playing: dict[int, object] = {}
        self.swap_index = None

    def on_tick(self, _now_ns: int) -> None:
        loop = self.gw.loop
        if loop.job is None:
            return
        if loop.job is not self.job:
            self.job, self.start = loop.job, loop.cycle
        if loop.playback is not None:
            self.playing[loop.cycle] = loop.playback
        action = self.actions.get((loop.job.id, loop.cycle - self.start))
        if action is not None:
            action(self)

    def correct(self) -> None:
        loop = self.gw.loop
        pb = loop.playback
        self.swap_index = int(pb.u) + 40
        new_plan = replan(pb.plan, self.swap_index, NUDGE)
        assert loop.offer_replan(pb, new_plan, self.swap_index, [0.0, 1.0, 0.5, 0.0, 0.0, 0.05])


@pytest.fixture
def cell(tmp_path):
    channel = f"sequence-{next(_channels)}"
    cfg = load_config(
        overrides={
            "can": {"channel": channel},
            "gateway": {"rt_priority": 0, "heartbeat_timeout_ms": 60000.0},
        }
    )
    clock = SteppedClock()
    drives = DriveSet(cfg, can.Bus(interface="virtual", channel=channel)).start(clock=False)
    gw = Gateway(cfg, bus=can.Bus(interface="virtual", channel=channel), clock=clock, record_dir=tmp_path)
    gw.loop.feedback_wait_s = FEEDBACK_WAIT_S
    try:
        gw.configure()
        gw.activate()
        yield cfg, gw, clock
    finally:
        gw.close()
        drives.stop()


def _wait(predicate, what: str, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def test_every_cycle_through_start_swap_pause_resume_abort_move_start_and_fault(cell):
    cfg, gw, clock = cell
    loop = gw.loop
    path_start = plan_path(cfg).pose[0]
    gw.move(path_start)
    gw.wait_idle(120.0)
    script = Script(
        gw,
        {
            (1, 300): Script.correct,
            (1, 900): lambda s: s.gw.loop.pause(),
            (1, 2200): lambda s: s.gw.loop.resume(),
            (1, 3400): lambda s: s.gw.loop.abort(),
            (2, 500): lambda s: s.gw.loop.on_fault(Fault("test", None, "injected by the test")),
        },
    )
    clock.on_tick = script.on_tick
    job = gw.command("start", StartRequest())
    assert job["phases"] == 1  # from the path's start: the path alone
    _wait(
        lambda: loop.last_job is not None and loop.last_job.state == "aborted" and loop.state == "IDLE",
        "abort",
    )
    gw.move(path_start)
    gw.wait_idle(120.0)
    gw.command("start", StartRequest())
    _wait(lambda: loop.state == "FAULT" and loop.playback is not None and loop.playback.stopped, "the stop")
    # The script notes cycles in which the index stands before it is unhooked: unhooked at once, the
    # cycle that stopped could go unnoted, and the last noted one was the ramp's last step (3e-6).
    stopped_at = loop.cycle
    _wait(lambda: max(script.playing) > stopped_at + 2, "cycles at rest")
    clock.on_tick = None
    for _ in range(20):  # a few cycles at rest after the stop
        cycle = loop.cycle
        _wait(lambda c=cycle: loop.cycle > c, "a cycle")
    gw.loop.flush_events()
    gw.record.flush()

    _header, rows, events = read_record(gw.record.path)
    rows = rows[np.isin(rows["cycle"], list(script.playing))]  # the two jobs' cycles
    cpu = np.array([cfg.axes[n].counts_per_unit for n in AXIS_NAMES])
    # 1. every cycle's targets: the playing plan's sample at the recorded index, in counts
    for row in rows:
        q = np.asarray(script.playing[int(row["cycle"])].sample(float(row["job_index"]))[0])
        assert np.array_equal(row["cmd"], np.round(q * cpu).astype(np.int64)), int(row["cycle"])
    # 2. the index: exactly one sample a cycle at full rate, never backwards, a smooth rate ramp
    cycles = rows["cycle"].astype(np.int64)
    playing = [script.playing[int(c)] for c in cycles]
    next_cycle = np.diff(cycles) == 1
    same_plan = next_cycle & np.array([a is b for a, b in itertools.pairwise(playing)])
    du = np.where(same_plan, np.diff(rows["job_index"]), np.nan)
    along = du[same_plan]
    assert (along >= 0).all() and (along <= 1.0 + 1e-12).all()
    assert np.isclose(along, 1.0).sum() > 1000
    jumps = np.abs(np.diff(du))  # NaN across a change of plan
    assert np.nanmax(jumps) < 0.05  # the cosine ramps: no jump in speed along the path
    # 3. the sequence ran as scripted, and the swap landed at its index
    states = [STATES[s] for s in rows["state"]]
    seen = [s for k, s in enumerate(states) if k == 0 or s != states[k - 1] or not next_cycle[k - 1]]
    assert seen == ["RUNNING", "PAUSING", "PAUSED", "RUNNING", "STOPPING", "RUNNING", "FAULT"], seen
    swaps = [k for k in np.flatnonzero(next_cycle & ~same_plan) if states[k] == states[k + 1] == "RUNNING"]
    assert len(swaps) == 1
    k = swaps[0]
    assert rows["job_index"][k + 1] == pytest.approx(rows["job_index"][k] + 1.0 - script.swap_index)
    # 4. no step beyond vmax in any cycle, the swap's and the stops' included
    step = (np.abs(np.diff(rows["cmd"].astype(np.int64), axis=0)) / cpu)[next_cycle]
    vmax = np.array([cfg.axes[n].vmax for n in AXIS_NAMES]) * cfg.cycle_s
    assert (step <= vmax + 1.0 / cpu).all()
    # 5. the fault: the path stopped on its way (the index stands), the cause recorded
    assert du[-1] == 0.0 and states[-1] == "FAULT"
    assert any(e.get("kind") == "state" and "FAULT" in (e.get("new"), e.get("state")) for e in events)
