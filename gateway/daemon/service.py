"""The daemon's Zenoh face: the command queryable, the status publisher.

- `cell/<id>/gateway/cmd/<verb>`: commands (gateway.messaging.gateway.VERBS), each served only on
  its exact key: one queryable on `cmd/**` answers a query on any other key (a wildcard such as
  `cmd/**`, several verbs, an unknown verb) with a refusal and runs nothing. The payload is validated
  as that verb's request model; the answer is a CommandReply: `reply` when the command succeeded,
  `reply_err` (same JSON, ok=false, one-line error) when it was refused. A refused command changes
  nothing. A request with a request_id runs once: a repeat gets the first answer (Answers).
- `cell/<id>/gateway/status`: GatewayStatus at gateway.status_hz.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict

from gateway.messaging import KeySpace, decode, encode
from gateway.messaging.gateway import REQUESTS, VERBS, CommandReply, GatewayStatus
from gateway.rt.clock import compute_thread

from .gateway import IMMEDIATE_VERBS, Gateway

log = logging.getLogger(__name__)


def parse_request(verb: str, payload: bytes | None):
    """The request model of `verb` from a query payload (empty = no arguments); MessageError if invalid."""
    return decode(REQUESTS[verb], bytes(payload or b"").strip() or b"{}", name=verb)


class Answers:
    """The answers of the last `capacity` requests by request id, so a repeat is answered, not run.

    `answer(request_id, what, run)` calls `run()` for a new id and keeps its (ok, payload); a repeat
    of the same request waits for the first run if it is still going and gets its answer; an id
    that arrives with another request (`what` differs) is refused.
    """

    def __init__(self, capacity: int = 1024):
        self.capacity = capacity
        self._lock = threading.Lock()
        self._entries: OrderedDict[str, tuple[str, threading.Event, list]] = OrderedDict()

    def answer(self, request_id: str, what: str, run) -> tuple[bool, bytes]:
        with self._lock:
            entry = self._entries.get(request_id)
            first = entry is None
            if first:
                entry = (what, threading.Event(), [])
                self._entries[request_id] = entry
                while len(self._entries) > self.capacity:
                    self._entries.popitem(last=False)
        seen, done, out = entry
        if seen != what:
            raise ValueError(f"request_id {request_id!r} was already used for another request")
        if first:
            try:
                out.append(run())
            finally:
                done.set()
        else:
            done.wait()
        if not out:  # the first run raised something unexpected: no answer to repeat
            raise RuntimeError(f"request_id {request_id!r}: the first run of this request failed")
        return out[0]


class ZenohService:
    """Declares the command queryable and runs the status publisher on an open Zenoh session."""

    def __init__(self, gateway: Gateway, session):
        self.gw = gateway
        self.session = session
        self.keys = KeySpace(gateway.cfg.cell_id)
        self._seq = 0
        self._seq_lock = threading.Lock()
        self._stop = threading.Event()
        self.answers = Answers()
        self._verbs = {self.keys.gateway_cmd(verb): verb for verb in VERBS}
        self._queryable = session.declare_queryable(self.keys.gateway_cmd("**"), self._on_query)
        self._publisher = session.declare_publisher(self.keys.gateway_status)
        self._thread = threading.Thread(target=self._publish_status, name="status-pub", daemon=True)
        self._thread.start()

    def _next_seq(self) -> int:
        with self._seq_lock:
            self._seq += 1
            return self._seq

    def _on_query(self, query) -> None:
        """Zenoh delivers the queries of one queryable one after the other: status, pause and abort
        are answered here, a long command (start, move, reset, align...) on a thread of its own, so
        an abort never waits behind an align."""
        verb = self._verbs.get(str(query.key_expr))
        if verb in IMMEDIATE_VERBS or verb is None:
            self._answer(query, verb)
        else:
            compute_thread(self._answer, f"cmd-{verb}", (query, verb)).start()  # a job's planning

    def _answer(self, query, verb: str | None) -> None:
        key = str(query.key_expr)
        try:
            if verb is None:
                exact = self.keys.gateway_cmd("<verb>")
                raise ValueError(
                    f"{key!r}: commands are served only on their exact key {exact}, "
                    f"<verb> one of {', '.join(VERBS)}; nothing was run"
                )
            payload = query.payload.to_bytes() if query.payload is not None else None
            request = parse_request(verb, payload)
            if request.request_id is None:
                ok, answer = self._run(verb, request)
            else:
                what = f"{verb} {request.model_dump_json(exclude={'stamp', 'seq'})}"
                ok, answer = self.answers.answer(request.request_id, what, lambda: self._run(verb, request))
        except Exception as exc:  # a request refused before it could run
            ok, answer = False, self._refusal(verb or "?", exc)
        try:
            if ok:
                query.reply(query.key_expr, answer)
            else:
                query.reply_err(answer)
        finally:
            # Finalize now: the client's get delivers its (consolidated) reply only when every
            # queryable has dropped its query, and a reference kept by a cycle while the real-time
            # loop has the garbage collector off would hold it until the client's timeout.
            drop = getattr(query, "drop", None)
            if drop is not None:
                drop()

    def _run(self, verb: str, request) -> tuple[bool, bytes]:
        """(ok, the encoded CommandReply) of one command; every refusal is answered, none kills the daemon."""
        try:
            result = self.gw.command(verb, request)
        except Exception as exc:
            return False, self._refusal(verb, exc)
        return True, encode(
            CommandReply(stamp=time.time(), seq=self._next_seq(), verb=verb, ok=True, result=result)
        )

    def _refusal(self, verb: str, exc: Exception) -> bytes:
        known = isinstance(exc, (ValueError, RuntimeError, TimeoutError))
        message = str(exc) if known else f"{type(exc).__name__}: {exc}"
        log.warning("command refused", extra={"fields": {"verb": verb, "error": message}})
        return encode(
            CommandReply(stamp=time.time(), seq=self._next_seq(), verb=verb, ok=False, error=message)
        )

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
        self._queryable.undeclare()
        self._publisher.undeclare()
