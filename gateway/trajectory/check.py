"""Axis limits of a sampled trajectory, by finite differences of the per-cycle targets.

The drive sees only the stream of position targets, one per cycle, so the limits are checked on
exactly that: velocity (q[k+1]-q[k])/dt, acceleration and jerk as the second and third differences
over dt^2 and dt^3. The stream is padded with the held first and last targets (the drive holds
position before and after a plan), so a plan that does not start or end at rest fails the check.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gateway.config import AXIS_NAMES
from gateway.config.trajectory import STOP_SHARE
from gateway.kinematics import JointSpace

from .errors import TrajectoryError

RATE_NAMES = ("velocity", "acceleration", "jerk")
TOLERANCE = 1e-6
"""Relative tolerance of the checks: round-off in the differences of float64 targets."""


@dataclass(frozen=True)
class Limits:
    """Per-axis rate limits (arrays in AXIS_NAMES order), the rows of `rates` being v, a, j."""

    rates: np.ndarray  # (3, 5): vmax, amax, jmax in unit/s, unit/s^2, unit/s^3

    @classmethod
    def of(cls, joints: JointSpace, fractions=(1.0, 1.0, 1.0)) -> Limits:
        """The joints' configured limits, each rate scaled by its fraction."""
        rates = (
            np.stack([joints.vmax, joints.amax, joints.jmax]) * np.asarray(fractions, dtype=float)[:, None]
        )
        rates.setflags(write=False)
        return cls(rates)

    @classmethod
    def stoppable(cls, joints: JointSpace) -> Limits:
        """The limits every plan keeps (moves, blends, the offline plan's checks): the configured
        ones, acceleration at STOP_SHARE, so that a stop begun in any cycle stays within amax."""
        return cls.of(joints, (1.0, STOP_SHARE, 1.0))

    @property
    def vmax(self) -> np.ndarray:
        return self.rates[0]

    @property
    def amax(self) -> np.ndarray:
        return self.rates[1]

    @property
    def jmax(self) -> np.ndarray:
        return self.rates[2]


def differences(
    q: np.ndarray, dt: float, before: np.ndarray | None = None, held: bool = True
) -> tuple[np.ndarray, ...]:
    """FD velocity, acceleration and jerk of targets (N, 5), padded with 3 targets on each side.

    After the stream the last target is held (a plan ends at rest; held=False: no padding, for a
    piece of a stream). Before it, `before` are the three targets already streamed (for a replan:
    continuity across the switch), or the first one held.
    """
    q = np.asarray(q, dtype=float)
    head = np.repeat(q[:1], 3, axis=0) if before is None else np.asarray(before, dtype=float)[-3:]
    extra = 3 if held else 0
    # work on (5, N) rows: differencing along contiguous memory is several times faster
    padded = np.empty((q.shape[1], len(head) + len(q) + extra))
    padded[:, : len(head)] = head.T
    padded[:, len(head) : len(head) + len(q)] = q.T
    padded[:, len(head) + len(q) :] = q[-1:].T
    v = np.diff(padded, axis=1) / dt
    a = np.diff(v, axis=1) / dt
    j = np.diff(a, axis=1) / dt
    return v.T, a.T, j.T


def peak_ratios(q: np.ndarray, dt: float, limits: Limits, before: np.ndarray | None = None) -> np.ndarray:
    """(3, 5): largest |FD rate| over the stream divided by its limit, rows v, a, j."""
    return np.stack([np.abs(d).max(axis=0) / lim for d, lim in zip(differences(q, dt, before), limits.rates)])


def sample_excess(q: np.ndarray, dt: float, limits: Limits) -> np.ndarray:
    """(N,) per target: the speed-equivalent excess max(v/vmax, sqrt(a/amax), cbrt(j/jmax)).

    Scaling the path speed by 1/r scales velocity by 1/r, acceleration by 1/r^2, jerk by 1/r^3 (for
    the dominant terms), so a value r > 1 says by how much the speed must come down near that target.
    """
    n = len(q)
    out = np.zeros(n)
    for d, lim, power in zip(differences(q, dt), limits.rates, (1.0, 0.5, 1.0 / 3.0)):
        r = (np.abs(d) / lim).max(axis=1) ** power
        # difference k of the padded stream spans targets around k - 3 .. k - 3 + order
        idx = np.clip(np.arange(len(r)) - 2, 0, n - 1)
        np.maximum.at(out, idx, r)
    return out


def require_within(
    q: np.ndarray, dt: float, limits: Limits, before: np.ndarray | None = None, what: str = "plan"
) -> np.ndarray:
    """Peak ratios (3, 5); raise TrajectoryError naming the axis and rate if any exceeds 1 + TOLERANCE."""
    ratios = peak_ratios(q, dt, limits, before)
    if (ratios > 1.0 + TOLERANCE).any():
        r, j = np.unravel_index(int(np.argmax(ratios)), ratios.shape)
        raise TrajectoryError(
            f"{what}: axis {AXIS_NAMES[j]} {RATE_NAMES[r]} reaches {ratios[r, j] * limits.rates[r, j]:.6g}, "
            f"beyond its limit {limits.rates[r, j]:.6g}"
        )
    return ratios
