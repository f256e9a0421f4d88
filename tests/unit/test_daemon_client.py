"""DaemonClient against real Zenoh sessions on loopback: a command is not lost to routing."""

from __future__ import annotations

import json
import threading
import time

import pytest

from gateway.config import PROJECT_CONFIG_DIR, load_config
from gateway.daemon.client import DaemonClient, DaemonError
from gateway.messaging import KeySpace, encode, open_session
from gateway.messaging.gateway import CommandReply
from tests.unit.test_gateway_zenoh import free_port

pytest.importorskip("zenoh")


def _cfg():
    return load_config(overrides={"zenoh": {"endpoint": f"tcp/127.0.0.1:{free_port()}"}})


def _status_answerer(seen: list[str]):
    """A stand-in for the daemon's status queryable: notes each request id, answers {"n": 1}."""

    def answer(query) -> None:
        seen.append(json.loads(query.payload.to_bytes())["request_id"])
        reply = CommandReply(stamp=time.time(), seq=len(seen), verb="status", ok=True, result={"n": 1})
        query.reply(query.key_expr, encode(reply))

    return answer


def test_a_command_that_finds_no_route_yet_is_asked_again_and_runs_once():
    """A peer session opens after Zenoh's scouting delay whether or not the daemon's declarations
    have come in (a loaded machine, a daemon stopped for a moment); a query sent before then ends
    at once, unheard. The client asks again until its timeout, with the same request id."""
    cfg = _cfg()
    seen: list[str] = []
    answer = _status_answerer(seen)
    hub = open_session(cfg, hub=True)  # listening, but its queryable comes later
    late = threading.Timer(
        1.5, lambda: hub.declare_queryable(KeySpace(cfg.cell_id).gateway_cmd("status"), answer)
    )
    try:
        with DaemonClient(cfg) as client:
            late.start()
            assert client.command("status", timeout=20.0) == {"n": 1}
        assert len(seen) == 1, seen
    finally:
        late.cancel()
        late.join()
        hub.close()


def test_no_daemon_listening_is_said_at_once():
    cfg = _cfg()
    with DaemonClient(cfg) as client:
        t0 = time.monotonic()
        with pytest.raises(DaemonError, match=f"status: no gateway daemon listening at {cfg.zenoh.endpoint}"):
            client.command("status", timeout=20.0)
        assert time.monotonic() - t0 < 5.0


def test_through_the_secure_hub_a_role_that_may_not_command_is_told_at_once(tmp_path):
    """In client mode the hub knows the daemon's routes: a query it ends unanswered was refused by
    its access control, and the client says so at once instead of asking again for a minute."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    base = load_config(PROJECT_CONFIG_DIR / "cell-secure.yaml", overrides={"zenoh": {"endpoint": endpoint}})
    hub = open_session(base, hub=True)
    hub.declare_queryable(KeySpace(base.cell_id).gateway_cmd("status"), _status_answerer([]))
    users = {"operator": "change-me-operator", "monitor": "change-me-monitor"}
    try:
        for user, password in users.items():
            (tmp_path / user).write_text(f"{user}:{password}\n")
            cfg = load_config(
                PROJECT_CONFIG_DIR / "cell-secure.yaml",
                overrides={"zenoh": {"endpoint": endpoint, "credentials_file": str(tmp_path / user)}},
            )
            with DaemonClient(cfg) as client:
                if user == "operator":
                    assert client.command("status", timeout=20.0) == {"n": 1}
                    continue
                t0 = time.monotonic()
                with pytest.raises(DaemonError, match="this user may not command the cell"):
                    client.command("status", timeout=20.0)
                assert time.monotonic() - t0 < 5.0
    finally:
        hub.close()
