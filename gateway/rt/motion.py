"""Playing a plan in the cycle, with a playback rate that ramps for pause, stop and resume.

A `Playback` walks a plan's samples at a fractional index `u` that advances by `rate` samples per
cycle (scaled by cycle_s / plan.dt). Pausing, aborting or stopping on a fault ramps the rate to 0
along a raised-cosine over a stop time long enough for every axis's deceleration limit, so the
platform stops ON the planned path (the path is a corridor) at a recorded index, and resumes from
there with the mirror ramp. The per-cycle work is a handful of float operations on 5-element lists:
the two samples around `u`, taken from the plan's arrays as lists each cycle. The plan is not turned
into Python lists up front: a path of 28 500 samples would be 13 MB of small objects per playback
(every job, every replan), and freeing them leaves the allocator's arenas fragmented, which made
the daemon's resident memory grow from job to job.

A time-scaled stop adds |q'| * ds/dt to each axis's acceleration; with the ramp time
T = pi * |v| / amax for the fastest-stopping axis (|v| its current speed) the added term is at most
amax / 2 on top of the plan's own.
"""

from __future__ import annotations

import math

import numpy as np


class Playback:
    """Stream a plan's axis values (plan.q, (N, 5)) and poses (plan.pose) sample by sample."""

    def __init__(self, plan, cycle_s: float, start_index: float = 0.0, name: str = "job"):
        self.plan = plan
        self.name = name
        self.q = np.asarray(plan.q, dtype=float)
        self.pose = np.asarray(plan.pose, dtype=float)
        self.n = len(self.q)
        progress = getattr(plan, "progress", None)  # a stand-in plan may have none: the index share
        self._progress = np.linspace(0.0, 1.0, self.n) if progress is None else np.asarray(progress)
        self.step = cycle_s / float(plan.dt)
        self.u = float(start_index)
        self.rate = 1.0
        self._ramp: tuple[float, float, int, int] | None = None  # (from, to, cycles, done)

    @property
    def done(self) -> bool:
        return self.u >= self.n - 1

    @property
    def stopped(self) -> bool:
        return self.rate == 0.0 and self._ramp is None

    @property
    def ramping(self) -> bool:
        return self._ramp is not None

    @property
    def progress(self) -> float:
        """Share of the path done (the plan's own progress: a replanned rest keeps counting on)."""
        return float(self._progress[min(int(self.u), self.n - 1)])

    def ramp_to(self, rate: float, cycles: int) -> None:
        """Ramp the playback rate from its current value to `rate` over `cycles` cycles."""
        if cycles <= 0:
            self.rate, self._ramp = rate, None
        else:
            self._ramp = (self.rate, rate, cycles, 0)

    def velocity(self) -> list[float]:
        """Current axis velocities (unit per cycle), from the plan's slope at u times the rate."""
        i = min(int(self.u), self.n - 2) if self.n > 1 else 0
        if self.n < 2:
            return [0.0] * 5
        a, b = self.q[i : i + 2].tolist()
        k = self.rate * self.step
        return [(bj - aj) * k for aj, bj in zip(a, b)]

    def advance(self, cycles: int = 1) -> tuple[list[float], list[float]]:
        """The sample `cycles` cycles on (more than one after SYNCs the drives bridged): (axis values
        q, planned pose), u moved on by the rate of each cycle."""
        for _ in range(cycles):
            if self._ramp is not None:
                r0, r1, ramp_cycles, k = self._ramp
                k += 1
                self.rate = r0 + (r1 - r0) * 0.5 * (1.0 - math.cos(math.pi * k / ramp_cycles))
                self._ramp = None if k >= ramp_cycles else (r0, r1, ramp_cycles, k)
                if self._ramp is None:
                    self.rate = r1
            self.u = min(self.u + self.rate * self.step, self.n - 1.0)
        return self.sample(self.u)

    def sample(self, u: float) -> tuple[list[float], list[float]]:
        i = int(u)
        if i >= self.n - 1:
            return self.q[-1].tolist(), self.pose[-1].tolist()
        f = u - i
        a, b = self.q[i : i + 2].tolist()
        pa, pb = self.pose[i : i + 2].tolist()
        return [x + f * (y - x) for x, y in zip(a, b)], [x + f * (y - x) for x, y in zip(pa, pb)]


def stop_cycles(velocity_per_cycle: list[float], amax: list[float], cycle_s: float, fixed_s: float) -> int:
    """Cycles of a raised-cosine stop: fixed_s if set, else max over axes of pi * |v| / amax.

    The ramp's own deceleration peaks at amax / 2; on top of a plan at up to STOP_SHARE of amax
    (gateway.config.trajectory) the axis stays within amax all the way down."""
    if fixed_s > 0:
        return max(1, round(fixed_s / cycle_s))
    t = max(math.pi * abs(v) / cycle_s / a for v, a in zip(velocity_per_cycle, amax))
    return max(1, math.ceil(t / cycle_s))
