"""Clocks of the real-time loop: the monotonic wall clock, or a stepped one for faster-than-real-time runs.

The loop only asks a clock for `now_ns()`, to `nap_until(t_ns)` (a plain sleep) and to
`sleep_until(deadline_ns)` (to the microsecond), so host tests and `cellgate demo` can step it as
fast as the simulated drives answer (`stepped = True` makes the loop call the clock's `synced()`
after each SYNC and wait for every drive's TPDO instead of for the wall clock).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import time
from collections.abc import Callable
from typing import Protocol

_PR_SET_TIMERSLACK = 29
_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4


class Clock(Protocol):
    stepped: bool

    def now_ns(self) -> int: ...

    def nap_until(self, t_ns: int) -> None: ...

    def sleep_until(self, deadline_ns: int) -> None: ...

    def release(self) -> None: ...

    def stamp(self) -> float:
        """Now, as the stamps of measurements are given: epoch seconds, or simulated seconds."""
        ...


class MonotonicClock:
    """time.monotonic_ns with a sleep-then-spin wait: sleep to `spin_ns` before the deadline, then spin.

    Sleeping alone overshoots by the timer slack and the scheduler's wake-up latency (about 100 us
    p99 here); the last `spin_ns` are burnt on the CPU to hit the deadline within a microsecond.

    Other Python threads of the process (Zenoh callbacks, workers, simulated drives) would take the GIL
    during the spin: from the spin's start until `release()` (called right before the SYNC is
    sent) the interpreter's switch interval is raised to `hold_s`, so the spinning thread keeps the
    GIL through its deadline; `release()` restores `switch_s` for the rest of the cycle.
    """

    stepped = False

    def __init__(self, spin_ns: int = 200_000, switch_s: float = 5e-5, hold_s: float = 0.005):
        self.spin_ns = spin_ns
        self.switch_s = switch_s
        self.hold_s = hold_s

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def nap_until(self, t_ns: int) -> None:
        remaining = t_ns - time.monotonic_ns()
        if remaining > 0:
            time.sleep(remaining / 1e9)

    def sleep_until(self, deadline_ns: int) -> None:
        now = time.monotonic_ns
        remaining = deadline_ns - self.spin_ns - now()
        if remaining > 0:
            time.sleep(remaining / 1e9)
        sys.setswitchinterval(self.hold_s)
        while now() < deadline_ns:
            pass

    def release(self) -> None:
        sys.setswitchinterval(self.switch_s)

    def stamp(self) -> float:
        return time.time()


class SteppedClock:
    """Simulated time: `sleep_until` jumps straight to the deadline, then calls `on_tick(now_ns)`.

    The loop calls sleep_until once per cycle, right before its SYNC, so `on_tick` is where a
    simulation runs what happens in that cycle (camera frames, the vision service, corrections) in
    the loop's own thread: a run is deterministic however fast the machine is.
    """

    stepped = True

    def __init__(self, start_ns: int = 0, on_tick: Callable[[int], None] | None = None):
        self._now = start_ns
        self.on_tick = on_tick
        self.on_sync: Callable[[], None] | None = None
        """Called by the loop right after each SYNC, before it reads the answers: where simulated
        drives that receive in the loop's thread answer it (drives.DriveSet.pump)."""
        self.epoch_ns = 0
        """stamp() counts from here: a simulation sets it at its job's start, so every stamp of a run
        is the same float however long the start-up took."""

    def now_ns(self) -> int:
        return self._now

    def nap_until(self, t_ns: int) -> None:
        self._now = max(self._now, t_ns)

    def sleep_until(self, deadline_ns: int) -> None:
        self._now = max(self._now, deadline_ns)
        if self.on_tick is not None:
            self.on_tick(self._now)

    def release(self) -> None:
        pass

    def synced(self) -> None:
        if self.on_sync is not None:
            self.on_sync()

    def stamp(self) -> float:
        return (self._now - self.epoch_ns) / 1e9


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


def lock_memory() -> str:
    """Lock the process's pages in RAM (mlockall, current and future, each once it is touched), as
    real-time processes do (cyclictest -m); returns what happened.

    A page of the loop's code or data that the kernel evicted under memory pressure costs a major
    fault when the loop touches it again: inside UML, whose files come through hostfs from a host
    with a cold page cache, the loop stood still for 264-376 ms at rest while a client process
    started and read its files (the gateway's stall fault). MCL_ONFAULT: without it every new
    mapping (a thread's 8 MB stack, an allocator's arena) is faulted in whole at once, and the loop
    stood still for 554 ms at rest as the daemon started its Zenoh threads."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) != 0:
            return f"not locked ({os.strerror(ctypes.get_errno())})"
    except (OSError, AttributeError) as exc:
        return f"not locked ({exc})"
    return "locked"


def compute_thread(target: Callable[..., object], name: str, args: tuple = ()):
    """A daemon thread for work that may take the CPU for a long time (planning a job, replans,
    the estimator's fits), always under the normal scheduler, whatever its parent's policy.

    Such work must never be SCHED_FIFO: a real-time thread that computes for hundreds of ms starves
    every thread below it on its core, the simulated drives' process (a heartbeat 327 ms late inside
    UML, at the job's start) and the kernel's softirq threads that deliver CAN frames. Threads
    inherit their creator's policy, and the daemon's Zenoh callback threads are SCHED_FIFO, so the
    thread drops to SCHED_OTHER itself; set_threads_realtime leaves it there.
    """
    import threading

    def run() -> None:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        target(*args)

    thread = threading.Thread(target=run, name=name, daemon=True)
    thread.cellgate_compute = True
    return thread


def set_threads_realtime(priority: int, skip: set[int] = frozenset()) -> int:
    """SCHED_FIFO at `priority` for every other live Python thread of this process (by native id),
    but those of compute_thread.

    A thread that holds the GIL and is preempted by another process stalls the loop thread (a
    priority inversion through the GIL): giving the helper threads (Zenoh, workers, simulated
    drives) a real-time priority just below the loop's avoids it. Returns how many threads were
    changed (0 without permission).
    """
    import threading

    changed = 0
    for thread in threading.enumerate():
        tid = thread.native_id
        if tid is None or tid in skip or thread is threading.current_thread():
            continue
        if getattr(thread, "cellgate_compute", False):
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            changed += 1
        except (PermissionError, OSError, ProcessLookupError):
            pass
    return changed
