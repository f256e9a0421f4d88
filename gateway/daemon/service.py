"""The daemon's Zenoh face: command queryables, the status publisher, the vision subscriber.

- `cell/<id>/gateway/cmd/<verb>`: one queryable per verb (gateway.messaging.gateway.VERBS). The
  payload is validated as that verb's request model; the answer is a CommandReply: `reply` when
  the command succeeded, `reply_err` (same JSON, ok=false, one-line error) when it was refused.
  A refused command changes nothing.
- `cell/<id>/gateway/status`: GatewayStatus at gateway.status_hz.
"""

from __future__ import annotations

import logging
import threading
import time

from gateway.messaging import KeySpace, decode, encode
from gateway.messaging.gateway import REQUESTS, VERBS, CommandReply, GatewayStatus

from .gateway import Gateway

log = logging.getLogger(__name__)


def parse_request(verb: str, payload: bytes | None):
    """The request model of `verb` from a query payload (empty = no arguments); MessageError if invalid."""
    return decode(REQUESTS[verb], bytes(payload or b"").strip() or b"{}", name=verb)


class ZenohService:
    """Declares the queryables and runs the status publisher on an open Zenoh session."""

    def __init__(self, gateway: Gateway, session):
        self.gw = gateway
        self.session = session
        self.keys = KeySpace(gateway.cfg.cell_id)
        self._seq = 0
        self._seq_lock = threading.Lock()
        self._stop = threading.Event()
        self._queryables = [
            session.declare_queryable(self.keys.gateway_cmd(verb), self._handler(verb)) for verb in VERBS
        ]
        self._publisher = session.declare_publisher(self.keys.gateway_status)
        self._thread = threading.Thread(target=self._publish_status, name="status-pub", daemon=True)
        self._thread.start()

    def _next_seq(self) -> int:
        with self._seq_lock:
            self._seq += 1
            return self._seq

    def _handler(self, verb: str):
        def on_query(query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else None
            try:
                request = parse_request(verb, payload)
                result = self.gw.command(verb, request)
                reply = CommandReply(
                    stamp=time.time(), seq=self._next_seq(), verb=verb, ok=True, result=result
                )
                query.reply(query.key_expr, encode(reply))
            except Exception as exc:  # every refusal is answered, none kills the daemon
                known = isinstance(exc, (ValueError, RuntimeError, TimeoutError))
                message = str(exc) if known else f"{type(exc).__name__}: {exc}"
                log.warning("command refused", extra={"fields": {"verb": verb, "error": message}})
                reply = CommandReply(
                    stamp=time.time(), seq=self._next_seq(), verb=verb, ok=False, error=message
                )
                query.reply_err(encode(reply))

        return on_query

    def _publish_status(self) -> None:
        period = 1.0 / self.gw.cfg.gateway.status_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                status = GatewayStatus(stamp=time.time(), seq=self._next_seq(), **self.gw.status())
                self._publisher.put(encode(status))
            except Exception as exc:  # a status that fails validation is logged, never published
                log.error("status not published", extra={"fields": {"error": str(exc)}})
            next_t += period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for q in self._queryables:
            q.undeclare()
        self._publisher.undeclare()
