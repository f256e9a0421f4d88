"""The daemon as its own process (`cellgate run --sim-drives`, virtual bus), commanded over Zenoh.

The CLI and raw Zenoh queries come from other processes (this test process and `cellgate`
subprocesses); bad commands get an error reply and change nothing; SIGTERM exits cleanly.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from gateway.config import PROJECT_CONFIG_DIR, load_config
from gateway.daemon.client import DaemonClient, DaemonError

CELLGATE = [sys.executable, "-m", "cellgate.main"]
ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    """(config path, process) of a running daemon with in-process simulated drives."""
    tmp = tmp_path_factory.mktemp("daemon")
    data = yaml.safe_load((PROJECT_CONFIG_DIR / "cell.yaml").read_text())
    data["zenoh"]["endpoint"] = f"tcp/127.0.0.1:{free_port()}"
    data["trajectory"]["path"] = str(PROJECT_CONFIG_DIR / "standard_path.csv")
    # This module tests the command interface. A shared CI machine can stall the one-process cell
    # (drives, loop and Zenoh in one interpreter) for a few hundred ms, which would fault it:
    # supervision gets wide windows here; tests/unit/test_gateway_loop.py tests the real ones.
    data["drives"] = {"eds": str(PROJECT_CONFIG_DIR / "drive.eds"), "sync_loss_periods": 500}
    data["gateway"] = {
        "record_dir": str(tmp / "runs"),
        "feedback_loss_cycles": 500,
        "overrun_limit": 500,
        "heartbeat_timeout_ms": 2000,
    }
    for axis in data["axes"].values():
        axis["following_error_window"] = 3 * axis["following_error_window"]
    data["can"]["channel"] = f"zt-{os.getpid()}"
    cfg_path = tmp / "cell.yaml"
    cfg_path.write_text(yaml.safe_dump(data))
    log = open(tmp / "daemon.log", "w+")  # noqa: SIM115
    proc = subprocess.Popen(
        [*CELLGATE, "run", "--config", str(cfg_path), "--sim-drives"], cwd=ROOT, stderr=log
    )
    deadline = time.monotonic() + 30
    while '"msg": "ready"' not in (tmp / "daemon.log").read_text():
        assert proc.poll() is None, (tmp / "daemon.log").read_text()
        assert time.monotonic() < deadline, "daemon not ready"
        time.sleep(0.1)
    yield cfg_path, proc, tmp / "daemon.log"
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    log.close()


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CELLGATE, *args], cwd=ROOT, capture_output=True, text=True, timeout=60)


def test_status_from_another_process(daemon):
    cfg_path, _, _ = daemon
    out = cli("status", "--config", str(cfg_path), "--json")
    assert out.returncode == 0, out.stderr
    status = json.loads(out.stdout)
    assert status["state"] == "IDLE" and status["job"] is None
    assert sorted(status["axes"]) == ["B1", "B2", "C", "X", "Y"]
    assert all(a["drive_state"] == "OPERATION ENABLED" for a in status["axes"].values())


@pytest.mark.parametrize(
    ("verb", "payload", "message"),
    [
        ("move", {"pose": [1.0, 2.0, 3.0, 4.0]}, "pose: List should have at least 5 items"),
        ("move", {"pose": [1.0, 2.0, 3.0, 4.0, float("nan")]}, "pose.4"),
        ("move", {"pose": [100.0, 0.0, 900.0, 0.0, 0.0], "speed": 3}, "speed: unknown key"),
        ("move", {"pose": [9000.0, 0.0, 900.0, 0.0, 0.0]}, "X = "),
        ("start", {"path": "/nonexistent/path.csv"}, "job files must lie in"),
        ("resume", {}, "cannot resume in state IDLE"),
        ("reset", {}, "cannot reset in state IDLE"),
    ],
)
def test_bad_commands_get_an_error_and_change_nothing(daemon, verb, payload, message):
    cfg_path, _, _ = daemon
    cfg = load_config(cfg_path)
    with DaemonClient(cfg) as client:
        if any(isinstance(v, float) and v != v for v in payload.get("pose", [])):
            raw = json.dumps(payload)  # NaN is not JSON; send it the way a careless client would
            replies = list(client.session.get(client.keys.gateway_cmd(verb), payload=raw, timeout=10))
            assert replies and replies[0].err is not None
            assert message in json.loads(replies[0].err.payload.to_bytes())["error"]
        else:
            with pytest.raises(DaemonError, match=message.replace("(", r"\(").replace(")", r"\)")):
                client.command(verb, **payload)
        status = client.next_status().model_dump()
    assert status["state"] == "IDLE" and status["job"] is None
    assert all(a["target_counts"] == 0 for a in status["axes"].values())


def test_not_json_payload_is_refused(daemon):
    cfg_path, _, _ = daemon
    with DaemonClient(load_config(cfg_path)) as client:
        replies = list(client.session.get(client.keys.gateway_cmd("pause"), payload=b"{oops", timeout=10))
    assert "payload is not JSON" in json.loads(replies[0].err.payload.to_bytes())["error"]


def test_cli_refusal_is_one_line_and_exit_2(daemon):
    cfg_path, _, _ = daemon
    out = cli("job", "resume", "--config", str(cfg_path))
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "cannot resume in state IDLE" in out.stderr


def await_state(client: DaemonClient, state: str, waiter: subprocess.Popen, timeout: float = 30.0) -> None:
    """Wait for the daemon to publish `state`; fail at once, with what was seen, if it cannot come."""
    seen: list[str] = []
    deadline = time.monotonic() + timeout
    while (status := client.next_status()).state != state:
        if not seen or seen[-1] != status.state:
            seen.append(status.state)
        if status.state == "FAULT" or waiter.poll() is not None or time.monotonic() > deadline:
            out, err = waiter.communicate(timeout=30) if waiter.poll() is not None else ("", "")
            pytest.fail(
                f"no {state}: states {seen}, fault {status.fault}, "
                f"`job start` exit {waiter.returncode}: {err.strip()} {out.strip()}"
            )


def test_job_start_wait_exits_1_when_aborted(daemon):
    cfg_path, _, _ = daemon
    waiter = subprocess.Popen(
        [*CELLGATE, "job", "start", "--wait", "--json", "--config", str(cfg_path)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    with DaemonClient(load_config(cfg_path)) as client:
        await_state(client, "RUNNING", waiter)
        time.sleep(0.5)
        assert client.command("pause")["state"] == "PAUSING"
        await_state(client, "PAUSED", waiter)
        assert client.command("abort")["state"] in ("IDLE", "STOPPING")
    out, err = waiter.communicate(timeout=30)
    assert waiter.returncode == 1, err
    result = json.loads(out)
    assert result["final"]["state"] == "aborted"


def test_sigterm_stops_cleanly(daemon):
    _, proc, log = daemon
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0
    lines = [json.loads(line) for line in log.read_text().splitlines() if line.startswith("{")]
    msgs = [line["msg"] for line in lines]
    assert "deactivated" in msgs and msgs.index("stopping") < msgs.index("deactivated") < msgs.index(
        "stopped"
    )
