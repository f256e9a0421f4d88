"""The drilling step through the daemon: `align` over Zenoh turns the tool normal to the panel, and
`abort` is answered at once while an align runs.

The real Gateway (master, loop, simulated drives on the virtual bus) serves commands on a real Zenoh
session on loopback; a laser publisher measures a tilted panel riding on the platform at the axes'
actual positions (vision.laser.sim.PanelLaser) and publishes the normals on cell/<id>/laser/normal.
"""

from __future__ import annotations

import contextlib
import itertools
import socket
import threading
import time

import can
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drives.driveset import DriveSet
from gateway.align import ToolFrame
from gateway.config import load_config
from gateway.daemon import Gateway
from gateway.daemon.client import DaemonClient, DaemonError
from gateway.daemon.service import ZenohService
from gateway.messaging import KeySpace, encode, open_session
from gateway.rt.clock import MonotonicClock
from vision.laser.normal import NormalEstimator
from vision.laser.sensors import SimulatedSensors
from vision.laser.sim import PanelLaser
from vision.laser.surfaces import Surface

START_AXES = np.array([100.0, 0.0, 300.0, 300.0, 0.0])
FACE_X = Rotation.from_euler("y", 90.0, degrees=True)  # the panel's normal along +X of the target frame
_channels = itertools.count()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def cell(tmp_path):
    """(cfg, gateway, client, laser publisher stop event) with the axes at START_AXES."""
    base = load_config()
    from gateway.kinematics import PosePlatform

    start = PosePlatform.from_config(base).forward(START_AXES)
    tool_at = (start[:3] + np.array([85.0, 4.0, -3.0])).tolist()  # 85 mm in front of the target
    channel = f"align-{next(_channels)}"
    cfg = load_config(
        overrides={
            "cycle_ms": 4.0,  # in one process with the loop the simulated drives keep up (test_gateway_loop)
            "can": {"channel": channel},
            "zenoh": {"endpoint": f"tcp/127.0.0.1:{_free_port()}"},
            "gateway": {
                "feedback_loss_cycles": 500,
                "heartbeat_timeout_ms": 2000.0,
                "stall_limit_ms": 2000.0,
            },
            "drives": {"sync_loss_periods": 500},
            "laser": {"tool_in_A": {"position_mm": tool_at, "rpy_deg": [0.0, -90.0, 0.0]}},
            # in-process drives on a loaded test machine lag: wide following-error windows
            "axes": {
                n: {"following_error_window": 10 * a.following_error_window} for n, a in base.axes.items()
            },
        }
    )
    with contextlib.ExitStack() as stack:  # whatever was made is closed, set-up failed or not
        drives = DriveSet(cfg, can.Bus(interface="virtual", channel=channel)).start()
        stack.callback(drives.stop)
        gw = Gateway(
            cfg,
            bus=can.Bus(interface="virtual", channel=channel),
            clock=MonotonicClock(spin_ns=0),
            record_dir=tmp_path,
        )
        stack.callback(gw.close)
        session = stack.enter_context(contextlib.closing(open_session(cfg, hub=True)))
        gw.session = session
        gw.configure()
        gw.activate()
        stack.enter_context(contextlib.closing(ZenohService(gw, session)))
        gw.move(start)
        gw.wait_idle(60.0)

        tool = ToolFrame.from_config(cfg.laser)
        sim = SimulatedSensors.from_config(cfg.laser, seed=3)
        panel = Surface.plate(rotation=FACE_X * Rotation.from_euler("xy", (1.2, -0.9), degrees=True))
        laser = PanelLaser(
            sim, NormalEstimator(sim.truth), panel, tool.rotation, tool.position, gw.motion.current_pose
        )
        stop = threading.Event()
        publisher = session.declare_publisher(KeySpace(cfg.cell_id).laser_normal)
        stack.callback(publisher.undeclare)

        def publish() -> None:
            while not stop.wait(0.05):
                publisher.put(encode(laser.measure()))

        thread = threading.Thread(target=publish, daemon=True)
        thread.start()
        stack.callback(thread.join, 2.0)
        stack.callback(stop.set)
        client = stack.enter_context(contextlib.closing(DaemonClient(cfg)))
        yield cfg, gw, client, laser


def test_align_over_zenoh_turns_the_tool_normal_to_the_panel(cell):
    cfg, gw, client, laser = cell
    assert laser.measure().tilt_deg > 1.0
    result = client.command("align", timeout=120.0)
    assert result["converged"], result
    assert result["tilt_deg"] <= cfg.laser.align.tolerance_deg
    assert laser.measure().tilt_deg <= 2 * cfg.laser.align.tolerance_deg  # measured again, independently
    assert gw.loop.state == "IDLE"


def test_abort_is_answered_at_once_while_an_align_runs(cell):
    _cfg, gw, client, _laser = cell
    outcome = {}

    def run_align() -> None:
        try:
            outcome["result"] = client.command("align", timeout=120.0)
        except DaemonError as exc:
            outcome["error"] = str(exc)

    thread = threading.Thread(target=run_align)
    thread.start()
    deadline = time.monotonic() + 30.0
    while gw.running_command != "align":
        assert time.monotonic() < deadline, "the align never started"
        time.sleep(0.002)
    sent = time.monotonic()
    with pytest.raises(DaemonError, match=r"busy: align in progress \(abort cancels it\)"):
        client.command("move", pose=[0.0, 0.0, 0.0, 0.0, 0.0], timeout=5.0)  # a second long command
    refused = time.monotonic() - sent
    sent = time.monotonic()
    reply = client.command("abort", timeout=5.0)
    took = time.monotonic() - sent
    thread.join(60.0)
    assert took < 0.1 and refused < 0.1, (took, refused)
    assert reply["cancelled"] == "align"
    assert "cancelled by abort" in outcome.get("error", "") or "cancelled" in str(outcome.get("result"))
    assert gw.running_command is None and gw.loop.state == "IDLE"
