"""Clocks of the real-time loop: the monotonic wall clock, or a stepped one for faster-than-real-time runs.

The loop only asks a clock for `now_ns()` and to `sleep_until(deadline_ns)`, so host tests and
`cellgate demo` can step it as fast as the simulated drives answer (`stepped = True` makes the loop
wait for every drive's TPDO after each SYNC instead of for the wall clock).
"""

from __future__ import annotations

import ctypes
import os
import time
from typing import Protocol

_PR_SET_TIMERSLACK = 29


class Clock(Protocol):
    stepped: bool

    def now_ns(self) -> int: ...

    def sleep_until(self, deadline_ns: int) -> None: ...


class MonotonicClock:
    """time.monotonic_ns with a sleep-then-spin wait: sleep to `spin_ns` before the deadline, then spin.

    Sleeping alone overshoots by the timer slack and the scheduler's wake-up latency (about 100 us
    p99 here); the last `spin_ns` are burnt on the CPU to hit the deadline within a microsecond.
    """

    stepped = False

    def __init__(self, spin_ns: int = 200_000):
        self.spin_ns = spin_ns

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, deadline_ns: int) -> None:
        now = time.monotonic_ns
        remaining = deadline_ns - self.spin_ns - now()
        if remaining > 0:
            time.sleep(remaining / 1e9)
        while now() < deadline_ns:
            pass


class SteppedClock:
    """Simulated time: `sleep_until` jumps straight to the deadline."""

    stepped = True

    def __init__(self, start_ns: int = 0):
        self._now = start_ns

    def now_ns(self) -> int:
        return self._now

    def sleep_until(self, deadline_ns: int) -> None:
        self._now = max(self._now, deadline_ns)


def set_realtime(priority: int) -> str:
    """Make the calling thread SCHED_FIFO at `priority` (and 1 ns timer slack); returns what happened.

    Without it (priority 0, or no permission: needs CAP_SYS_NICE or an rtprio limit) the loop runs
    under the normal scheduler: it still keeps absolute deadlines, but other processes can delay a
    wake-up by milliseconds, which shows up as jitter, late and missed cycles in the statistics.
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0)
    except (OSError, AttributeError):
        pass
    if priority <= 0:
        return "normal scheduling (gateway.rt_priority = 0)"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as exc:
        return f"normal scheduling: SCHED_FIFO {priority} refused ({exc.strerror or exc})"
    return f"SCHED_FIFO priority {priority}"
