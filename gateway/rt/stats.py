"""Cycle timing statistics: SYNC jitter, late, missed and overrun cycles, CPU share.

The loop stores one int per cycle in a preallocated ring (no allocation in the cycle); percentiles
are computed on demand, outside the cycle.

- jitter: deviation of each SYNC's send time from its ideal time (absolute deadline).
- late: cycles whose RPDOs were not all written by their SYNC's ideal time (so the SYNC went late).
- missed: cycle slots with no SYNC at all (the loop fell more than a whole period behind).
- overrun: a cycle whose work ran past the next deadline.
- held: cycles that repeated the previous targets because those may have missed their SYNC (the
  kernel-timed SYNC went out while the RPDOs were being written); the plan waited one cycle.
"""

from __future__ import annotations

import time

import numpy as np


class CycleStats:
    def __init__(self, capacity: int = 1 << 16):
        self._jitter = np.zeros(capacity, dtype=np.int64)
        self._busy = np.zeros(capacity, dtype=np.int64)
        self.cycles = 0
        self.late = 0
        self.missed = 0
        self.overruns = 0
        self.held = 0
        self.consecutive_overruns = 0
        self._cpu0 = self._cpu1 = 0  # thread CPU time is per thread: sampled from the first record()
        self._wall0 = self._wall1 = 0

    def record(self, jitter_ns: int, busy_ns: int) -> None:
        i = self.cycles % len(self._jitter)
        self._jitter[i] = jitter_ns
        self._busy[i] = busy_ns
        self.cycles += 1
        if self.cycles == 1:
            self._cpu0 = self._cpu1 = time.thread_time_ns()
            self._wall0 = self._wall1 = time.monotonic_ns()
        elif not self.cycles & 0xFF:  # thread CPU time of the loop thread, sampled from that thread
            self._cpu1 = time.thread_time_ns()
            self._wall1 = time.monotonic_ns()

    def history(self, window: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(signed jitter, busy time), us, of the last `window` cycles (default: all the ring holds)."""
        n = min(self.cycles, len(self._jitter), window or len(self._jitter))
        end = self.cycles % len(self._jitter)
        idx = np.arange(end - n, end) % len(self._jitter)
        return self._jitter[idx] / 1000.0, self._busy[idx] / 1000.0

    def summary(self, window: int | None = None) -> dict:
        """Statistics over the last `window` cycles (default: all the ring holds); counters are totals."""
        jit, busy = self.history(window)
        jit, n = np.abs(jit), len(jit)
        wall = self._wall1 - self._wall0

        def pct(a, q):
            return float(np.percentile(a, q)) if n else 0.0

        return {
            "cycles": self.cycles,
            "jitter_us": {"p50": pct(jit, 50), "p99": pct(jit, 99), "max": float(jit.max()) if n else 0.0},
            "busy_us": {"p50": pct(busy, 50), "p99": pct(busy, 99), "max": float(busy.max()) if n else 0.0},
            "late": self.late,
            "missed": self.missed,
            "overruns": self.overruns,
            "held": self.held,
            "cpu_share": (self._cpu1 - self._cpu0) / wall if wall > 0 else 0.0,
        }
