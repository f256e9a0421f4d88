"""Faults injected on a real vcan0 (inside UML), with `cellgate run` and `cellgate drives` as
separate processes (test_gateway_vcan's `cell`): the drives' process killed mid-job and restarted;
junk frames at the highest-priority identifiers, then an EMCY storm, from a stranger on the bus.
The host runs the same faults on python-can's virtual bus (tests/unit/test_fault_injection.py).
"""

from __future__ import annotations

import random
import struct
import time

import can
import pytest

from gateway.daemon.client import DaemonError
from tests.unit.test_fault_injection import junk_frames

from .harness import DrivesProcess
from .test_gateway_vcan import HEARTBEAT_TIMEOUT_MS, _check_end, _fault_wall_time, _wait_status, cell

pytestmark = pytest.mark.vcan
__all__ = ["cell"]


def _running_at(client, index: int = 200):
    return _wait_status(client, lambda s: s.state == "RUNNING" and (s.job.index or 0) > index)


def _reset_and_resume_complete(cfg_path, short, client, attempts: int = 1) -> None:
    """`attempts` > 1: a reset refused (a node not answering yet) is tried again a second later."""
    _wait_status(client, lambda s: s.job.paused_at is not None, timeout=30)
    for attempt in range(attempts):
        try:
            assert client.command("reset")["state"] == "PAUSED"
            break
        except DaemonError:
            if attempt == attempts - 1:
                raise
            time.sleep(1.0)
    client.command("resume")
    status = _wait_status(client, lambda s: s.job.state in ("completed", "aborted", "faulted"), timeout=240)
    assert status.job.state == "completed", status.fault
    _check_end(cfg_path, short, status)


def _send(bus: can.BusABC, msg: can.Message) -> None:
    """vcan0's transmit queue is short: a full one (ENOBUFS) is waited out, not dropped."""
    for _ in range(100):
        try:
            return bus.send(msg)
        except can.CanOperationError:
            time.sleep(0.001)
    raise AssertionError("vcan0 refused a frame 100 times")


def test_the_drives_process_killed_mid_job_faults_the_cell_and_a_restart_resumes(cell, tmp_path):
    """SIGKILL of `cellgate drives` mid-job: FAULT (heartbeat or feedback) within the heartbeat
    timeout, every axis's ramp along the path; drives started again (at their power-on position),
    `reset` reconfigures them and `resume` rejoins the path and completes the job."""
    cfg_path, short, drives, client = cell
    client.command("start", path=str(short))
    _running_at(client)
    drives.proc.kill()
    killed = time.time()
    status = _wait_status(client, lambda s: s.state == "FAULT", timeout=30)
    assert status.fault.kind in ("heartbeat", "feedback"), status.fault
    since = _fault_wall_time(cfg_path) - killed
    print(f"drives killed: FAULT {since:.3f} s after")
    assert since <= HEARTBEAT_TIMEOUT_MS / 1000 + 2.0  # UML stalls for up to 600 ms now and then
    drives.stop()
    again = DrivesProcess([], log=tmp_path / "drives-again.err", config=str(cfg_path)).start()
    try:  # the new process has booted; its nodes may need a moment more in UML before they answer
        _reset_and_resume_complete(cfg_path, short, client, attempts=3)
    finally:
        again.stop()


def test_junk_frames_move_nothing_and_an_emcy_storm_stops_the_cell_once(cell):
    """1000 random frames at 0x001-0x07F (the identifiers that win arbitration over every CANopen
    service but NMT) mid-job: the job goes on. Then 2000 EMCY frames of node 3 (B1): FAULT `emcy` on
    B1, a controlled stop, and after `reset` the job resumes and completes."""
    cfg_path, short, _drives, client = cell
    client.command("start", path=str(short))
    _running_at(client)
    rng = random.Random(7)
    emcy = can.Message(arbitration_id=0x83, data=struct.pack("<HB5x", 0x5441, 0x21), is_extended_id=False)
    with can.Bus(interface="socketcan", channel="vcan0") as bus:
        for frame in junk_frames(rng, 1000):
            _send(bus, frame)
        status = client.next_status(timeout=10)
        assert status.state == "RUNNING" and status.fault is None, (status.state, status.fault)
        stormed = time.time()
        for _ in range(2000):
            _send(bus, emcy)
    status = _wait_status(client, lambda s: s.state == "FAULT", timeout=30)
    assert status.fault.kind == "emcy" and status.fault.axis == "B1", status.fault
    print(f"EMCY storm on vcan0: FAULT {_fault_wall_time(cfg_path) - stormed:.3f} s after it began")
    time.sleep(1.0)  # the storm is over: the cause stays until a reset, nothing more is queued
    assert client.next_status(timeout=10).state == "FAULT"
    _reset_and_resume_complete(cfg_path, short, client)
