"""Issue 16's defects 1, 2, 3, 4, 6, 7 and 8, each reproduced against a running daemon or its parts.

The daemon is the one of test_gateway_zenoh (`cellgate run --sim-drives` in its own process, plain
config); the secure-config tests open a hub the way the daemon does.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from gateway.config import PROJECT_CONFIG_DIR, ConfigError, config_from_dict, load_config
from gateway.daemon.client import DaemonClient, DaemonError
from gateway.messaging.session import zenoh_config
from gateway.record import CYCLE_DTYPE, RunRecord, latest_record, read_record
from tests.unit import test_gateway_zenoh
from tests.unit.test_gateway_zenoh import CELLGATE, ROOT, free_port

daemon = test_gateway_zenoh.daemon  # the running daemon fixture (this module gets its own)

zenoh = pytest.importorskip("zenoh")
SECURE = PROJECT_CONFIG_DIR / "cell-secure.yaml"


def refusal(client: DaemonClient, verb: str, timeout: float = 10.0, **args) -> tuple[str, float]:
    """(the daemon's one-line refusal, seconds it took)."""
    t0 = time.monotonic()
    with pytest.raises(DaemonError) as err:
        client.command(verb, timeout=timeout, **args)
    message = str(err.value)
    assert "\n" not in message
    return message, time.monotonic() - t0


def assert_idle(client: DaemonClient) -> None:
    status = client.next_status()
    assert status.state == "IDLE" and status.fault is None, status.fault


# -- defect 1: a device, FIFO or huge file as the job path ------------------------------------------
def test_a_job_path_that_is_no_regular_file_is_refused_at_once(daemon):
    cfg_path, _, _ = daemon
    here = cfg_path.parent
    fifo = here / "fifo.csv"
    os.mkfifo(fifo)
    (here / "zero.csv").symlink_to("/dev/zero")
    big = here / "big.csv"
    big.write_text("x_mm,z_mm,alpha_deg\n" + "0,0,0\n" * 800_000)  # 4.8 MB
    with DaemonClient(load_config(cfg_path)) as client:
        for path, message in (
            ("/dev/zero", "job files must lie in"),
            (str(here / "zero.csv"), "job files must lie in"),  # the link leads outside
            (str(fifo), "not a regular file"),
            ("fifo.csv", "not a regular file"),  # relative names are taken from the config's directory
            (str(big), "4800020 bytes, more than the 4194304 a path file may have"),
        ):
            text, took = refusal(client, "start", path=path)
            assert message in text and took < 5.0, (path, text, took)
        assert_idle(client)


# -- defect 2: a file the caller may not read, and a line's content in the error --------------------
def test_a_job_file_is_never_echoed(daemon):
    cfg_path, _, log = daemon
    here = cfg_path.parent
    (here / "secret.csv").write_text("root:*:19000:0:99999:7:::\n")
    (here / "rows.csv").write_text("x_mm,z_mm,alpha_deg\n0,0,0\nhunter2,0,0\n")
    with DaemonClient(load_config(cfg_path)) as client:
        shadow, _ = refusal(client, "start", path="/etc/shadow")
        header, _ = refusal(client, "start", path="secret.csv")
        row, _ = refusal(client, "start", path=str(here / "rows.csv"))
        assert_idle(client)
    assert "job files must lie in" in shadow
    assert header.endswith(
        "secret.csv:1: column 1 of 1 is not a known column; the header must name x_mm,z_mm,alpha_deg"
    )
    assert row.endswith("rows.csv:3: x_mm is not a number")
    time.sleep(0.3)
    for text in (shadow, header, row, log.read_text()):
        assert "root:" not in text and "hunter2" not in text


# -- defect 4: one query on cmd/** ran every verb ---------------------------------------------------
@pytest.mark.parametrize("key", ["cell/1/gateway/cmd/**", "cell/1/gateway/cmd/*", "cell/1/gateway/cmd/st$*"])
def test_a_wildcard_command_runs_nothing(daemon, key):
    cfg_path, _, _ = daemon
    with DaemonClient(load_config(cfg_path)) as client:
        replies = list(client.session.get(key, payload="{}", timeout=10))
        assert len(replies) == 1 and replies[0].err is not None
        answer = json.loads(replies[0].err.payload.to_bytes())
        assert "commands are served only on their exact key" in answer["error"]
        status = client.next_status()
    assert status.state == "IDLE" and status.job is None


def test_status_queries_are_neither_events_nor_log_lines(daemon):
    cfg_path, _, log = daemon
    with DaemonClient(load_config(cfg_path)) as client:
        for _ in range(3):
            assert client.command("status")["state"] == "IDLE"
    time.sleep(0.5)  # the record flushes every 0.2 s
    _, _, events = read_record(latest_record(cfg_path.parent / "runs"))
    assert not [e for e in events if e["kind"] == "command" and e.get("verb") == "status"]
    logged = [json.loads(line) for line in log.read_text().splitlines() if line.startswith("{")]
    assert not [e for e in logged if e.get("verb") == "status"]


def test_a_repeated_request_is_answered_not_run_twice(daemon):
    cfg_path, _, _ = daemon
    with DaemonClient(load_config(cfg_path)) as client:
        first = client.command("start", request_id="job-42")
        again = client.command("start", request_id="job-42")  # run twice, it would be refused (RUNNING)
        assert again == first
        reused, _ = refusal(client, "abort", request_id="job-42")
        assert "request_id 'job-42' was already used for another request" in reused
        client.command("abort")
        deadline = time.monotonic() + 30
        while (status := client.next_status()).state != "IDLE":
            assert time.monotonic() < deadline and status.state != "FAULT", status
    assert status.job.id == first["job"] and status.job.state == "aborted"


# -- defect 3 (replay): one vision message sent five times -------------------------------------------
class _Sample:
    def __init__(self, payload: bytes, key: str = "cell/1/vision/pose"):
        self.payload = SimpleNamespace(to_bytes=lambda: payload)
        self.key_expr = key
        self.source_info = None


def test_a_repeated_vision_pose_is_refused_and_counted(correction_worker):
    worker, seen = correction_worker
    pose = {"stamp": time.time(), "seq": 7, "position_mm": [0.0, -15.0, 0.0], "rpy_deg": [None, 0.0, 0.0]}
    payload = json.dumps({**pose, "valid": True, "stage": "track"}).encode()
    for _ in range(5):
        worker._on_sample(_Sample(payload))
    time.sleep(0.1)
    assert seen["replayed"] == 4 and seen["handled"] == 1


def test_replay_guard_per_source_and_forgetting():
    from gateway.messaging.replay import ReplayGuard

    now = [0.0]
    guard = ReplayGuard(forget_s=0.5, clock=lambda: now[0])
    assert guard.check("a", 1, 10.0) is None
    assert "seq 1 is not after 1" in guard.check("a", 1, 11.0)
    assert "stamp 10.000000 is not after 10.000000" in guard.check("a", 2, 10.0)
    assert guard.check("b", 1, 10.0) is None  # another source has its own history
    assert guard.check("a", 2, 10.5) is None
    now[0] = 0.4
    assert guard.check("a", 0, 20.0) is not None  # a restart is heard only once the source is forgotten
    now[0] = 1.0
    assert guard.check("a", 0, 20.0) is None
    assert guard.refused == 3


# -- defect 6: the secure config from another working directory -------------------------------------
def secure(endpoint: str, **zenoh_keys):
    return load_config(SECURE, overrides={"zenoh": {"endpoint": endpoint, **zenoh_keys}})


def test_the_secure_config_works_from_any_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = secure(f"tcp/127.0.0.1:{free_port()}")
    conf = zenoh_config(cfg, hub=True)
    assert json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) == str(
        PROJECT_CONFIG_DIR / "zenoh-users.txt"
    )
    hub = zenoh.open(conf)  # main: "Invalid user-password dictionary file"
    try:
        with DaemonClient(cfg) as client, pytest.raises(DaemonError, match="nothing published"):
            client.next_status(timeout=0.5)  # authenticated and connected; this bare hub publishes nothing
    finally:
        hub.close()


# -- defect 7: endpoints, YAML, and a client that cannot authenticate -------------------------------
def test_a_client_that_cannot_authenticate_says_so_in_one_line(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(DaemonError, match=f"no gateway daemon listening at {endpoint}"):
        DaemonClient(secure(endpoint))
    wrong = tmp_path / "wrong.txt"
    wrong.write_text("operator:guess\n")
    hub = zenoh.open(zenoh_config(secure(endpoint), hub=True))
    try:
        with pytest.raises(DaemonError) as err:
            DaemonClient(secure(endpoint, credentials_file=str(wrong)))
    finally:
        hub.close()
    assert str(err.value) == (
        f"the gateway daemon at {endpoint} refused this session: authentication failed for user "
        "'operator'; check the credentials against the daemon's users"
    )


def test_the_cli_says_so_in_one_line_too(tmp_path):
    data = yaml.safe_load(SECURE.read_text())
    data["zenoh"].update(
        endpoint=f"tcp/127.0.0.1:{free_port()}", config_file=str(PROJECT_CONFIG_DIR / "zenoh-secure.json5")
    )
    data["laser"]["calibration"] = str(PROJECT_CONFIG_DIR / data["laser"]["calibration"])
    data["trajectory"]["path"] = str(PROJECT_CONFIG_DIR / data["trajectory"]["path"])
    (tmp_path / "cell.yaml").write_text(yaml.safe_dump(data))
    (tmp_path / "me.txt").write_text("monitor:change-me-monitor\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "CELLGATE_ZENOH_CREDENTIALS": str(tmp_path / "me.txt")}
    out = subprocess.run(
        [*CELLGATE, "status", "--config", "cell.yaml"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert "cellgate status: error: no gateway daemon listening at" in out.stderr


def test_a_public_endpoint_needs_allow_remote_and_authentication(tmp_path):
    raw = yaml.safe_load(SECURE.read_text())

    def with_zenoh(**keys) -> dict:
        return {**raw, "zenoh": {**raw["zenoh"], **keys}}

    with pytest.raises(
        ConfigError, match=r"zenoh: tcp/0\.0\.0\.0:7447 is not a loopback address; set zenoh\.allow_remote"
    ):
        config_from_dict(with_zenoh(endpoint="tcp/0.0.0.0:7447"), source=SECURE)
    with pytest.raises(ConfigError, match=r"allow_remote needs authentication: set zenoh\.config_file"):
        config_from_dict(
            with_zenoh(endpoint="tcp/0.0.0.0:7447", allow_remote=True, config_file=None), source=SECURE
        )
    (tmp_path / "open.json5").write_text("{}\n")
    plain = with_zenoh(
        endpoint="tcp/0.0.0.0:7447", allow_remote=True, config_file=str(tmp_path / "open.json5")
    )
    with pytest.raises(ConfigError, match=r"allow_remote needs authentication: set transport/auth/usrpwd"):
        zenoh_config(config_from_dict(plain, source=SECURE), hub=True)
    allowed = config_from_dict(with_zenoh(endpoint="tcp/0.0.0.0:7447", allow_remote=True), source=SECURE)
    assert json.loads(zenoh_config(allowed, hub=True).get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    for loopback in ("tcp/127.0.0.2:7447", "tcp/[::1]:7447", "tcp/localhost:7447"):
        config_from_dict(with_zenoh(endpoint=loopback), source=SECURE)


def _yaml_error(tmp_path, text: str) -> str:
    (tmp_path / "cell.yaml").write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(tmp_path / "cell.yaml")
    assert "\n" not in str(err.value)
    return str(err.value)


def test_yaml_duplicate_keys_and_1_1_numbers(tmp_path):
    text = (PROJECT_CONFIG_DIR / "cell.yaml").read_text()
    x_line = next(line for line in text.splitlines() if line.startswith("  X:"))
    first = text.splitlines().index(x_line) + 1
    twice = text.replace(x_line, f"{x_line}\n{x_line}")
    assert _yaml_error(tmp_path, twice).endswith(
        f":{first + 1}:3: YAML error: duplicate key 'X' (first given on line {first})"
    )
    assert _yaml_error(tmp_path, text.replace("cycle_ms: 2.0", "cycle_ms: 1e12")).endswith(
        "cycle_ms: Input should be less than or equal to 100"
    )
    assert "010 is an octal number in YAML 1.1; write it without the leading 0" in _yaml_error(
        tmp_path, text.replace("node_id: 1,", "node_id: 010,")
    )
    assert "1:30 is a base-60 number in YAML 1.1" in _yaml_error(
        tmp_path, text.replace("cycle_ms: 2.0", "cycle_ms: 1:30")
    )
    (tmp_path / "cell.yaml").write_text(text.replace("cycle_ms: 2.0", "cycle_ms: 2e0"))
    (tmp_path / "standard_path.csv").symlink_to(PROJECT_CONFIG_DIR / "standard_path.csv")
    (tmp_path / "laser_cal.json").symlink_to(PROJECT_CONFIG_DIR / "laser_cal.json")
    assert load_config(tmp_path / "cell.yaml").cycle_ms == 2.0


# -- defect 8: the record header ---------------------------------------------------------------------
def test_the_record_header_holds_the_config_and_a_usable_dtype(cfg, tmp_path):
    rec = RunRecord(cfg, tmp_path)
    rec.row()["cycle"] = 3
    rec.commit()
    rec.close()
    header = json.loads((rec.path / "header.json").read_text())
    assert np.dtype(header["dtype"]) == CYCLE_DTYPE
    assert np.fromfile(rec.path / "cycles.bin", dtype=np.dtype(header["dtype"]))["cycle"].tolist() == [3]
    assert config_from_dict(header["config"]).model_dump() == cfg.model_dump()
