"""Replay protection of measurements: per source, only messages newer than the last accepted one.

A measurement (a vision pose, a laser normal) is accepted only if both its seq and its stamp are
greater than those of the last one accepted from the same source; anything else (a message sent
twice, replayed later, or reordered) is refused with a reason and counted. The source is the key
expression the message came on (the access control lets one role publish each key), refined by the
Zenoh source id when the publisher attaches one.

A source that has sent nothing acceptable for `forget_s` is forgotten, so a restarted publisher
(whose seq starts again at 0) is heard again after that time. Choose `forget_s` no shorter than the
age beyond which the receiver refuses measurements as stale (correction.max_age_s plus
max_future_s): a replay of a message older than the forgotten state is then refused as stale.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass


@dataclass
class _Last:
    seq: int
    stamp: float
    at: float


class ReplayGuard:
    """Per-source newest (seq, stamp); `check` returns None to accept or the reason to refuse."""

    def __init__(self, forget_s: float, clock=time.monotonic):
        self.forget_s = forget_s
        self.refused = 0
        self._clock = clock
        self._last: dict[str, _Last] = {}
        self._lock = threading.Lock()

    @staticmethod
    def source_of(sample) -> str:
        """The source of a Zenoh sample: its key expression, and the publisher's id if it sent one."""
        info = getattr(sample, "source_info", None)
        source_id = getattr(info, "source_id", None) if info is not None else None
        return f"{sample.key_expr}#{source_id}" if source_id is not None else str(sample.key_expr)

    def check(self, source: str, seq: int, stamp: float) -> str | None:
        now = self._clock()
        with self._lock:
            last = self._last.get(source)
            if last is not None and now - last.at > self.forget_s:
                last = None
            if last is not None and seq <= last.seq:
                reason = f"replayed or reordered: seq {seq} is not after {last.seq} from {source}"
            elif last is not None and stamp <= last.stamp:
                reason = (
                    f"replayed or reordered: stamp {stamp:.6f} is not after {last.stamp:.6f} from {source}"
                )
            else:
                self._last[source] = _Last(seq, stamp, now)
                return None
            self.refused += 1
            return reason
