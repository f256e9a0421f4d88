"""`cellgate drives` as a process on the virtual bus: ready line, stdin control, clean SIGTERM, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cellgate.main import main

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--fault", "9:0x5000"], "--fault: no drive with node id 9"),
        (["--silence", "Q"], "--silence: unknown axis 'Q'"),
        (["--drop-tpdo", "1:-2"], "drop takes a count"),
        (["--sync-loss-periods", "0"], "drives.sync_loss_periods"),
        (["--bus", "socketcan:no-such-can"], "can: cannot open socketcan:no-such-can"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, message, capsys):
    assert main(["drives", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


def test_malformed_bus_flag_is_a_usage_error():
    with pytest.raises(SystemExit) as exc:
        main(["drives", "--bus", "vcan0"])
    assert exc.value.code == 2


def test_process_ready_control_and_sigterm():
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "cellgate.main", "drives", "--silence", "C"],
        cwd=REPO,
        env=env,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        ready = json.loads(proc.stdout.readline())
        assert ready["ready"] and ready["nodes"] == {"X": 1, "Y": 2, "B1": 3, "B2": 4, "C": 5}
        proc.stdin.write("status C\nfault 1 0x5000\nstatus 1\n")
        proc.stdin.flush()
        assert json.loads(proc.stdout.readline())["silenced"] is True
        assert proc.stdout.readline().strip() == "ok fault 1 0x5000"
        status = json.loads(proc.stdout.readline())
        assert status["state"] == "FAULT" and status["error_code"] == 0x5000
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    assert proc.stderr.read() == ""


def test_udp_multicast_is_refused_outside_a_loopback_only_namespace(capsys):
    from gateway.canbus import foreign_interfaces

    if not foreign_interfaces():
        pytest.skip("this process already runs in a loopback-only network namespace")
    assert main(["drives", "--bus", "udp_multicast:239.74.163.2"]) == 2
    err = capsys.readouterr().err.strip()
    assert "udp_multicast runs only in a network namespace with loopback alone" in err and "\n" not in err


_SDO_OVER_MULTICAST = """
import subprocess, sys, canopen
from gateway.canbus import open_bus
from gateway.config.bus import CanConfig
cfg = CanConfig(interface="udp_multicast", channel="239.74.163.2")
cmd = [sys.executable, "-m", "cellgate.main", "drives", "--bus", "udp_multicast:239.74.163.2"]
drives = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
assert drives.stdout.readline().startswith('{"ready": true')
net = canopen.Network(open_bus(cfg)); net.connect()
node = net.add_node(5, "config/drive.eds")
print(hex(node.sdo[0x1000].raw), node.sdo[0x1018][4].raw)
net.disconnect(); drives.terminate(); sys.exit(drives.wait(10))
"""


def test_drives_process_answers_sdo_over_udp_multicast_in_a_private_namespace():
    from cellgate import netns

    if not netns.available():
        pytest.skip("no loopback-only network namespace here (needs root or user namespaces)")
    out = subprocess.run(
        netns.command([sys.executable, "-c", _SDO_OVER_MULTICAST]),
        cwd=REPO,
        env={
            **os.environ,
            "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
        },
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["0x20192", "5"]


def test_a_sigterm_to_the_namespace_runner_stops_its_command(tmp_path):
    """netns.run passes SIGTERM on: a benchmark stopped from outside stops the processes it started."""
    from cellgate import netns

    if not netns.available():
        pytest.skip("no loopback-only network namespace here (needs root or user namespaces)")
    pid_file = tmp_path / "pid"
    inner = f"import os, time; open({str(pid_file)!r}, 'w').write(str(os.getpid())); time.sleep(60)"
    runner = subprocess.Popen(
        [
            sys.executable,
            "-c",
            f"import sys; from cellgate import netns; sys.exit(netns.run({[sys.executable, '-c', inner]!r}))",
        ],
        cwd=REPO,
    )
    deadline = time.monotonic() + 20
    while not (pid_file.exists() and pid_file.read_text()):
        assert time.monotonic() < deadline and runner.poll() is None
        time.sleep(0.05)
    inner_pid = int(pid_file.read_text())
    runner.terminate()
    runner.wait(10)
    with pytest.raises(ProcessLookupError):
        os.kill(inner_pid, 0)
