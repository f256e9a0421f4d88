"""Roles of the shipped secure config, by key, with real Zenoh sessions on loopback.

The hub is opened from config/cell-secure.yaml exactly as the daemon opens it (its users file, its
access control); every role connects with its own credentials file as a service would. Each role
tries every key: publishing each measurement and the status, querying a command, reading each key.
"""

from __future__ import annotations

import socket
import threading
import time

import pytest

from gateway.config import PROJECT_CONFIG_DIR, load_config
from gateway.messaging.session import zenoh_config

zenoh = pytest.importorskip("zenoh")

SECURE = PROJECT_CONFIG_DIR / "cell-secure.yaml"
ROLES = ("operator", "vision", "laser", "monitor")
KEYS = ("vision/pose", "laser/normal", "camera/image", "laser/raw", "gateway/status")
PUBLISHES = {
    "operator": set(),
    "vision": {"vision/pose", "camera/image"},
    "laser": {"laser/normal", "laser/raw"},
}
PUBLISHES["monitor"] = set()
READS = {
    "operator": set(KEYS),
    "vision": {"gateway/status", "camera/image"},
    "laser": {"gateway/status", "laser/raw"},
    "monitor": {"gateway/status"},
}
SETTLE_S = 1.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def role_config(endpoint: str, role: str, credentials: str | None = None):
    file = credentials or str(PROJECT_CONFIG_DIR / "credentials" / f"{role}.txt")
    return load_config(SECURE, overrides={"zenoh": {"endpoint": endpoint, "credentials_file": file}})


@pytest.fixture(scope="module")
def cell():
    """(endpoint, hub session, {key: [payloads the hub received]}, {role: session})."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    hub = zenoh.open(zenoh_config(role_config(endpoint, "operator"), hub=True))
    received: dict[str, list[str]] = {k: [] for k in KEYS}
    lock = threading.Lock()

    def keep(sample) -> None:
        with lock:
            received[str(sample.key_expr).removeprefix("cell/1/")].append(sample.payload.to_string())

    subs = [hub.declare_subscriber("cell/1/**", keep)]
    queryable = hub.declare_queryable(  # as the daemon's: one queryable for every command key
        "cell/1/gateway/cmd/**", lambda q: q.reply(q.key_expr, b'{"ok": true}')
    )
    sessions = {role: zenoh.open(zenoh_config(role_config(endpoint, role))) for role in ROLES}
    time.sleep(0.5)  # the declarations reach every session
    yield endpoint, hub, received, sessions
    for s in sessions.values():
        s.close()
    queryable.undeclare()
    for sub in subs:
        sub.undeclare()
    hub.close()


def test_each_role_publishes_only_its_own_keys(cell):
    _, _, received, sessions = cell
    for role, session in sessions.items():
        for key in KEYS:
            session.put(f"cell/1/{key}", role)
    time.sleep(SETTLE_S)
    got = {(key, role) for key, payloads in received.items() for role in payloads}
    assert got == {(key, role) for role in ROLES for key in PUBLISHES[role]}


def test_only_the_operator_commands(cell):
    _, _, _, sessions = cell
    answered = {
        role: [r.ok is not None for r in session.get("cell/1/gateway/cmd/status", timeout=SETTLE_S)]
        for role, session in sessions.items()
    }
    assert answered == {"operator": [True], "vision": [], "laser": [], "monitor": []}


def test_a_wildcard_command_query_does_not_pass_the_hub(cell):
    _, _, _, sessions = cell
    assert list(sessions["operator"].get("cell/1/gateway/cmd/**", timeout=SETTLE_S)) == []


def test_each_role_reads_only_what_it_may(cell):
    _, hub, _, sessions = cell
    seen: dict[str, set[str]] = {role: set() for role in ROLES}
    lock = threading.Lock()

    def watcher(role):
        def on_sample(sample) -> None:
            with lock:
                seen[role].add(str(sample.key_expr).removeprefix("cell/1/"))

        return on_sample

    subs = [
        s.declare_subscriber(f"cell/1/{key}", watcher(role)) for role, s in sessions.items() for key in KEYS
    ]
    time.sleep(0.5)
    for _ in range(3):
        for key in KEYS:
            hub.put(f"cell/1/{key}", b"hub")
        time.sleep(0.1)
    time.sleep(SETTLE_S)
    for sub in subs:
        sub.undeclare()
    assert seen == READS


def test_a_wrong_password_cannot_connect(cell, tmp_path):
    endpoint = cell[0]
    creds = tmp_path / "wrong.txt"
    creds.write_text("operator:not-the-password\n")
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(zenoh_config(role_config(endpoint, "operator", str(creds))))


def test_a_wildcard_subscription_beyond_the_role_is_refused(cell):
    _, hub, _, sessions = cell
    seen = []
    sub = sessions["monitor"].declare_subscriber("cell/1/**", lambda s: seen.append(str(s.key_expr)))
    time.sleep(0.5)
    hub.put("cell/1/gateway/status", b"hub")
    hub.put("cell/1/vision/pose", b"hub")
    time.sleep(SETTLE_S)
    sub.undeclare()
    assert seen == []
