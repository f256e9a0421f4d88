"""`cellgate drives` as a process on the virtual bus: ready line, stdin control, clean SIGTERM, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tools.cli.main import main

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
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli.main", "drives", "--silence", "C"],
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
