"""Talking to a running daemon over Zenoh: commands (queries) and status (subscription)."""

from __future__ import annotations

import contextlib
import json
import threading
import time
import uuid

from gateway.config import CellConfig
from gateway.errors import CellgateError
from gateway.messaging import KeySpace, MessageError, decode, open_session
from gateway.messaging.gateway import CommandReply, GatewayStatus
from gateway.messaging.session import HubUnreachable, hub_listening, not_listening, zenoh_config

ROUTE_RETRY_S = 0.1
"""Pause before a command whose query found no route is sent again (see DaemonClient.command)."""


class DaemonError(CellgateError, ValueError):
    """The daemon refused a command, or did not answer."""


class DaemonClient:
    """One Zenoh session to the daemon of a cell (use as a context manager)."""

    def __init__(self, cfg: CellConfig):
        self.cfg = cfg
        self.keys = KeySpace(cfg.cell_id)
        try:
            self.session = open_session(cfg)
        except HubUnreachable as exc:
            raise DaemonError(str(exc)) from None
        # A client-mode session goes through the hub, which knows the daemon's routes: a query it
        # ends unanswered was refused (access control) or has no daemon, and is not asked again.
        self.peer = json.loads(zenoh_config(cfg).get_json("mode")) == "peer"
        self._seq = 0

    def __enter__(self) -> DaemonClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.session.close()

    def command(self, verb: str, timeout: float = 60.0, request_id: str | None = None, **args) -> dict:
        """Send a command; its result object, or DaemonError with the daemon's one-line reason.

        Every command carries a request id (a fresh one unless given): the daemon runs a request
        once and answers a repeat of it (a retry after a lost answer) with the first answer.
        """
        self._seq += 1
        request = {"stamp": time.time(), "seq": self._seq, "request_id": request_id or uuid.uuid4().hex}
        payload = json.dumps({**request, **args}, allow_nan=False)
        deadline = time.monotonic() + timeout
        while True:
            remaining = max(deadline - time.monotonic(), 0.01)
            replies = self.session.get(self.keys.gateway_cmd(verb), payload=payload, timeout=remaining)
            for reply in replies:
                sample = reply.ok if reply.ok is not None else reply.err
                try:
                    answer = decode(CommandReply, sample.payload.to_bytes())
                except MessageError as exc:
                    raise DaemonError(f"{verb}: unreadable reply from the daemon: {exc}") from exc
                if not answer.ok:
                    raise DaemonError(f"{verb}: {answer.error}")
                return answer.result or {}
            # No reply long before the timeout: the query found no route yet. A peer session opens
            # after at most Zenoh's scouting delay (500 ms) whether or not the daemon's declarations
            # have come in, and a query sent before they do ends at once, unheard (a loaded machine,
            # a daemon busy for a moment). Ask again; the request id makes a repeat run only once.
            if time.monotonic() + ROUTE_RETRY_S >= deadline:
                break
            if not self.peer:
                raise DaemonError(
                    f"{verb}: the hub at {self.cfg.zenoh.endpoint} ended the query unanswered: this "
                    "user may not command the cell, or no daemon serves it"
                )
            if not hub_listening(self.cfg, timeout=min(1.0, max(deadline - time.monotonic(), 0.01))):
                raise DaemonError(f"{verb}: {not_listening(self.cfg)}")
            time.sleep(ROUTE_RETRY_S)
        raise DaemonError(
            f"{verb}: no answer from the gateway daemon of cell {self.cfg.cell_id} at "
            f"{self.cfg.zenoh.endpoint} within {timeout:g} s (is `cellgate run` running?)"
        )

    def watch_status(self, callback) -> object:
        """Call `callback(GatewayStatus)` for every published status; returns the subscriber."""

        def on_sample(sample) -> None:
            with contextlib.suppress(MessageError):  # a CLI viewer only shows valid statuses
                callback(decode(GatewayStatus, sample.payload.to_bytes()))

        return self.session.declare_subscriber(self.keys.gateway_status, on_sample)

    def next_status(self, timeout: float = 5.0) -> GatewayStatus:
        """The next published status."""
        got: list[GatewayStatus] = []
        ready = threading.Event()

        def keep(status: GatewayStatus) -> None:
            got.append(status)
            ready.set()

        sub = self.watch_status(keep)
        try:
            if not ready.wait(timeout):
                raise DaemonError(
                    f"status: nothing published on {self.keys.gateway_status} within {timeout:g} s "
                    f"(is `cellgate run` running?)"
                )
            return got[0]
        finally:
            sub.undeclare()
