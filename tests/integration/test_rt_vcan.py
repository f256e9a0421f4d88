"""The default job at its real speeds on vcan0 (inside UML), as deployed and with the loop stalled.

`cellgate drives`, `cellgate run` and `cellgate job start --wait` as separate processes, the
default cell at an 8 ms cycle with the kernel-timed SYNC (socketcan BCM) and the simulator's
default step tolerance (1.5 vmax): a drive faults with EMCY 0x8400 the first time it latches two
cycles of motion at once. In the stalled run, while the path streams, the daemon is stopped
(SIGSTOP) for 1.5 and for 5 cycles; the kernel keeps sending SYNC meanwhile, so the RPDOs of those
cycles straddle SYNCs, and the record must show the held cycles. Both must complete without a fault.
cyclictest runs beside at the loop's period and priority, and a failure says what it saw: inside UML
the guest itself holds such a thread for up to about 0.2 s.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import yaml

from gateway.config import AXIS_NAMES, PROJECT_CONFIG_DIR, load_config
from gateway.record import latest_record, read_record

from .harness import REPO, Cyclictest, DrivesProcess, daemon_process

pytestmark = pytest.mark.vcan
JOB = ["nice", "-n", "10", sys.executable, "-m", "cellgate.main", "job", "start", "--wait", "--json"]
"""The operator's client, below the cell's real-time processes."""
WINDOWS_MS = (8.0, 40.0, 250.0)
"""One cycle; 40 ms (X at the default job's 54 mm/s crosses its 2 mm following-error window in
37 ms); the default stall limit."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def default_cell(tmp_path):
    """(config path, daemon process): the default cell at 8 ms on vcan0, daemon ready."""
    data = yaml.safe_load((PROJECT_CONFIG_DIR / "cell.yaml").read_text())
    data["cycle_ms"] = 8.0
    data["can"] = {"interface": "socketcan", "channel": "vcan0", "bitrate": 1000000}
    data["zenoh"]["endpoint"] = f"tcp/127.0.0.1:{_free_port()}"
    (tmp_path / "zenoh.json5").write_text("{transport: {shared_memory: {enabled: false}}}\n")
    data["zenoh"]["config_file"] = str(tmp_path / "zenoh.json5")  # UML has no POSIX shared memory
    data["trajectory"]["path"] = str(PROJECT_CONFIG_DIR / "standard_path.csv")
    data["drives"] = {"eds": str(PROJECT_CONFIG_DIR / "drive.eds")}
    # boot and SDO timeouts only: every motion window and speed stays the default cell's
    data["gateway"] = {
        "record_dir": str(tmp_path / "runs"),
        "boot_timeout_s": 30.0,
        "sdo_timeout_s": 2.0,
        "enable_timeout_s": 3.0,
        "rt_priority": 50,
    }
    cfg_path = tmp_path / "cell.yaml"
    cfg_path.write_text(yaml.safe_dump(data))
    machine = Cyclictest(tmp_path / "cyclictest.json", data["cycle_ms"], data["gateway"]["rt_priority"])
    drives = DrivesProcess([], log=tmp_path / "drives.err", config=str(cfg_path)).start()
    machine.start()
    try:
        try:
            with daemon_process(cfg_path, tmp_path) as daemon:
                yield cfg_path, daemon, tmp_path, machine
        except AssertionError as exc:  # the daemon did not come up: say what the machine did meanwhile
            machine.stop()
            raise AssertionError(f"{exc}\n{machine.summary(WINDOWS_MS)}") from None
    finally:
        machine.stop()
        drives.stop()


def _stall(pid: int, seconds: float) -> None:
    os.kill(pid, signal.SIGSTOP)
    time.sleep(seconds)
    os.kill(pid, signal.SIGCONT)


AS_IS = pytest.mark.xfail(
    reason="issue 11, open: inside UML 10 of 18 attempts passed before 2026-12-17, none of 27 "
    "that day; the cell at 8 ms keeps the guest's one CPU all but full, and cyclictest beside, at the "
    "loop's FIFO 50 and 8 ms, saw wake-ups up to 63-281 ms late; the faults: at rest a heartbeat lost "
    "for 302-424 ms, the loop stalled 264-360 ms or feedback lost for 51 cycles; in the job the drives' "
    "answers read cycles late (before 7f806c9, docs/rt-loop.md), or a held target's swing after the "
    "loop stood still 56 ms (X's 0x8611)",
    strict=False,
)
STALLED = pytest.mark.xfail(
    reason="issue 11, open: at 8 ms and 0.9 vmax a target held for g cycles (a stall, or g held cycles "
    "after a late one) puts a drive v*g*dt off it: 2.16 mm for X after 5 cycles against its 2 mm "
    "window (the simulated motor: -1.73/+2.19 mm), so the 5-cycle stall and UML's own 40-50 ms bursts "
    "(the loop busy 10-14 ms for 5 cycles) end in a following-error fault, the gateway's or the drive's "
    "0x8611; no run showed 0x8400",
    strict=False,
)


@pytest.mark.parametrize(
    "stall_cycles",
    [
        pytest.param((), id="as-is", marks=AS_IS),
        pytest.param((1.5, 5.0), id="stalled-1.5-and-5-cycles", marks=STALLED),
    ],
)
def test_default_job_completes_at_8ms(default_cell, stall_cycles):
    """As deployed; and with the daemon stopped for 1.5 and for 5 cycles on the path, 25 and 30 s
    after the client started (every axis moving), the kernel's SYNC going on."""
    cfg_path, daemon, tmp, machine = default_cell
    cfg = load_config(cfg_path)

    def stalls() -> None:
        for k, cycles in enumerate(stall_cycles):
            time.sleep(5.0 if k else 25.0)
            _stall(daemon.pid, cycles * cfg.cycle_s)

    staller = threading.Thread(target=stalls)
    staller.start()
    out = subprocess.run(
        [*JOB, "--config", str(cfg_path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=400,
    )
    staller.join()
    machine.stop()
    beside = machine.summary(WINDOWS_MS)
    print(beside)
    log = (tmp / "daemon.err").read_text()[-3000:] + (tmp / "drives.err").read_text()[-1500:]
    assert out.returncode == 0, out.stdout + out.stderr + log + "\n" + beside
    assert json.loads(out.stdout)["final"]["state"] == "completed"

    time.sleep(1.0)  # the record's writer flushes every 0.2 s
    _, rows, events = read_record(latest_record(cfg.resolve(cfg.gateway.record_dir)))
    faults = [e for e in events if e.get("kind") == "state" and e.get("new") == "FAULT"]
    assert not faults, faults
    assert not stall_cycles or rows["held"].sum() >= 1, "the stalls left no held cycle in the record"
    # no target step beyond what the axis can do in one SYNC period (the drives' 0x8400 check)
    cpu = np.array([cfg.axes[n].counts_per_unit for n in AXIS_NAMES])
    vmax = np.array([cfg.axes[n].vmax for n in AXIS_NAMES])
    step = np.abs(np.diff(rows["cmd"], axis=0)) / cpu
    assert (step <= vmax * cfg.cycle_s * 1.01 + 2 / cpu).all(), step.max(axis=0) / (vmax * cfg.cycle_s)
