"""The Plan: the per-cycle axis targets the real-time loop streams, precomputed and immutable."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gateway.kinematics import PosePlatform

from .check import Limits


@dataclass(frozen=True, eq=False)
class Plan:
    """Per-cycle targets, sample k for time t[k] = k * dt; the RT loop only indexes these arrays.

    dt: cycle, s. t: (N,) time from the plan's start, s (t[0] = 0).
    pose: (N, 5) commanded target pose in frame A [x, y, z (mm), pitch, yaw (deg)] (= FK of q).
    q: (N, 5) axis values in AXIS_NAMES order (X, Y, B1, B2 in mm, C in deg).
    counts: (N, 5) int64 encoder counts of q (JointSpace.to_counts).
    qd: (N, 5) axis velocity, unit/s (central differences; a feed-forward, not a command).
    progress: (N,) share of the path done, 0 at the start, 1 at the end.
    path: (M, 5) the Cartesian reference path in A (poses): the corridor is measured against it.
    roll_deg: largest leftover roll along the path the platform cannot produce (reported, degrees).
    limits: the axis limits the plan was made within (the configured ones times the fractions).
    full_limits: the limits every plan keeps: the configured ones, acceleration at STOP_SHARE
      (Limits.stoppable).
    platform: the kinematics model (for replanning).
    correction: 4x4 transform in A: every correction applied so far, composed (identity if none).
    settled_index: first sample from which the plan follows `path` exactly; before it, a correction is
      still being blended in (0 for a plan without a pending blend).
    corridor_mm: largest distance of the commanded target from `path` from settled_index on, mm.
    corridor_limit_mm: the corridor it was checked against (trajectory.corridor_mm; inf for a move).
    history: (3, 5) the targets streamed just before sample 0 (q[0] held for a plan from rest; the
      old plan's for a replan), so a replan from any index checks continuity across the switch.
    """

    dt: float
    t: np.ndarray
    pose: np.ndarray
    q: np.ndarray
    counts: np.ndarray
    qd: np.ndarray
    progress: np.ndarray
    path: np.ndarray
    roll_deg: float
    limits: Limits
    full_limits: Limits
    platform: PosePlatform = field(repr=False)
    correction: np.ndarray = field(default_factory=lambda: np.eye(4))
    settled_index: int = 0
    corridor_mm: float = 0.0
    corridor_limit_mm: float = np.inf
    history: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.history is None:
            object.__setattr__(self, "history", np.repeat(self.q[:1], 3, axis=0))
        for name in ("t", "pose", "q", "counts", "qd", "progress", "path", "correction", "history"):
            getattr(self, name).setflags(write=False)

    def __repr__(self) -> str:
        return (
            f"Plan({len(self)} targets, dt={self.dt:g} s, duration={self.duration:.3f} s, "
            f"settled_index={self.settled_index}, corridor_mm={self.corridor_mm:.4g})"
        )

    def __len__(self) -> int:
        return len(self.t)

    @property
    def duration(self) -> float:
        """Time from the first to the last target, s."""
        return float(self.t[-1])

    def index_at(self, time: float) -> int:
        """The sample at or just before `time` (s from the plan's start), clamped to the plan."""
        return int(np.clip(np.floor(time / self.dt + 1e-9), 0, len(self) - 1))

    def pose_at(self, time: float) -> np.ndarray:
        """Commanded pose (5,) at `time` (s from the plan's start), linear between samples."""
        k = self.index_at(time)
        if k >= len(self) - 1:
            return self.pose[-1].copy()
        w = time / self.dt - k
        return (1.0 - w) * self.pose[k] + w * self.pose[k + 1]
