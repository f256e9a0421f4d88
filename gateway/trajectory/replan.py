"""Replanning the rest of a plan after a correction (eq. 13), and point-to-point moves.

replan: the corrected path is {nA_i} = nT * {(n-1)A_i} (eq. 13). The rest of the plan keeps its
time law; the axis targets move from the old path's to the corrected path's by a blend weight

    q(t) = q_old(t) + w(u) * (q_new(t) - q_old(t)),   u = (t - t_index) / T_blend,
    w(u) = 35u^4 - 84u^5 + 70u^6 - 20u^7   (w, w', w'', w''' = 0 at u = 0; w = 1, w', w'', w''' = 0 at u = 1)

so position, velocity, acceleration and jerk are continuous at the switch and where the blend ends.
The blend's own rates are w' d/T, w'' d/T^2, w''' d/T^3 for an axis offset d, so T_blend is the
shortest time that keeps them within the authority the offline plan left free (its limit
fractions), checked by finite differences together with the three targets already streamed, and
lengthened until the whole stream is within the configured limits. Nothing heavy: one vectorized
IK of the remaining targets and one check, a few milliseconds for a whole path.

plan_move: Ruckig's time-optimal, jerk-limited, time-synchronized move of all five axes from rest
to rest, sampled at the cycle.
"""

from __future__ import annotations

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory
from scipy.spatial.transform import Rotation

from gateway.config import CellConfig
from gateway.kinematics import PosePlatform

from .check import Limits, differences
from .errors import TrajectoryError
from .path import apply_transform, homogeneous
from .plan import Plan
from .timing import make_plan

# extreme values of w', w'', w''' of the septic smoothstep on [0, 1]
_W_PEAKS = np.array([2.1875, 7.5132, 52.5])
_MIN_BLEND_S = 0.5
_BLEND_TRIES = 8


def correction_matrix(correction) -> np.ndarray:
    """A 4x4 homogeneous transform in A from a 4x4 array or a (Rotation, translation_mm) pair."""
    if isinstance(correction, tuple):
        rotation, translation = correction
        if not isinstance(rotation, Rotation):
            raise TrajectoryError("a correction pair is (scipy Rotation, translation in mm)")
        T = homogeneous(rotation, np.asarray(translation, dtype=float).reshape(3))
    else:
        T = np.asarray(correction, dtype=float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise TrajectoryError(f"a correction is a finite 4x4 transform, got shape {T.shape}")
    R = T[:3, :3]
    if (
        not np.allclose(R @ R.T, np.eye(3), atol=1e-9)
        or np.linalg.det(R) < 0
        or not np.allclose(T[3], [0, 0, 0, 1])
    ):
        raise TrajectoryError("a correction must be rigid: orthonormal rotation, last row 0 0 0 1")
    return T


def replan(plan: Plan, index: int, correction) -> Plan:
    """The rest of `plan` from sample `index` on, with the rigid `correction` blended in.

    correction: a 4x4 homogeneous transform nT in frame A, applied on the left of every remaining
    pose (eq. 13), or a pair (scipy Rotation, translation in mm) meaning [R, p]. The returned plan's
    sample 0 is `plan`'s sample `index` (same target; its t starts again at 0, so the caller's clock
    for the new plan starts at the time of `index`), and its stream continues `plan`'s without a step
    in position, velocity, acceleration or jerk. Its `path` is the corrected path, its `correction`
    the composition of all corrections so far, its `settled_index` the sample where the blend ends.
    """
    if not 0 <= index < len(plan):
        raise TrajectoryError(f"replan index {index} is outside the plan (0 .. {len(plan) - 1})")
    T = correction_matrix(correction)
    platform = plan.platform
    q_old = plan.q[index:]
    new_pose, roll = apply_transform(T, plan.pose[index:])
    q_new = platform.inverse(new_pose, check_limits=False)  # make_plan checks the travel of the result
    path, path_roll = apply_transform(T, plan.path)
    before = np.concatenate([plan.history, plan.q[:index]])[-3:] if index < 3 else plan.q[index - 3 : index]
    offset = q_new - q_old
    blend_s = _shortest_blend(q_old, offset, before, plan)
    for _ in range(_BLEND_TRIES):
        n = int(np.ceil(blend_s / plan.dt))
        q = _blend(q_old, q_new, n)
        pose = _held(new_pose, len(q)).copy()  # after the blend the targets are IK(new_pose) exactly
        pose[: n + 1] = platform.forward(q[: n + 1])
        try:
            return make_plan(
                platform,
                q,
                plan.dt,
                path,
                _held(plan.progress[index:], len(q)),
                np.concatenate([roll, path_roll]),
                plan.limits,
                plan.corridor_limit_mm,
                check=plan.full_limits,
                before=before,
                correction=T @ plan.correction,
                settled_index=n,
                # a rigid motion keeps distances: after the blend the targets are as far from the
                # corrected path as the old ones were from the old path
                deviation=plan.corridor_mm,
                pose=pose,
            )
        except TrajectoryError:
            blend_s *= 1.5
    raise TrajectoryError(
        f"the correction cannot be blended in within the axis limits (blends up to {blend_s / 1.5:.1f} s)"
    )


def _shortest_blend(q_old: np.ndarray, offset: np.ndarray, before: np.ndarray, plan: Plan) -> float:
    """The shortest blend time (s) whose own rates fit in the authority the old stream leaves free.

    Over a blend of T the old stream uses at most `used` (finite differences over that window), and
    the rates add (|old + blend| <= |old| + |blend|), so T fits if w' d/T <= vmax - used_v, and so on,
    for the largest offset d in the window. Both sides grow with T: the smallest T that fits is found
    by growing it from _MIN_BLEND_S in steps of 25%.
    """
    floor = 0.05 * plan.full_limits.rates  # never plan on less than 5% of a limit
    blend_s = _MIN_BLEND_S
    for _ in range(40):
        n = int(np.ceil(blend_s / plan.dt)) + 1
        used = np.stack([np.abs(d).max(axis=0) for d in differences(q_old[:n], plan.dt, before, held=False)])
        if _blend_time(offset[:n], np.maximum(plan.full_limits.rates - used, floor)) <= blend_s:
            break
        blend_s *= 1.25
    return blend_s


def _blend_time(offset: np.ndarray, free: np.ndarray) -> float:
    """Shortest blend (s) whose rates w' d/T, w" d/T^2, w'" d/T^3 fit in `free` (3, 5) for offsets d."""
    need = _W_PEAKS[:, None] * np.abs(offset).max(axis=0) / free
    return max(
        _MIN_BLEND_S, float(need[0].max()), float(np.sqrt(need[1].max())), float(np.cbrt(need[2].max()))
    )


def _blend(q_old: np.ndarray, q_new: np.ndarray, n: int) -> np.ndarray:
    """q_old + w(k / n) (q_new - q_old), both held at their last target if the blend outlasts them."""
    length = max(len(q_old), n + 1)
    q_old, q_new = _held(q_old, length), _held(q_new, length)
    u = np.minimum(np.arange(length) / n, 1.0)
    w = u**4 * (35.0 - 84.0 * u + 70.0 * u**2 - 20.0 * u**3)
    return q_old + w[:, None] * (q_new - q_old)


def _held(values: np.ndarray, length: int) -> np.ndarray:
    """`values` extended to `length` rows by repeating its last row."""
    extra = length - len(values)
    return values if extra <= 0 else np.concatenate([values, np.repeat(values[-1:], extra, axis=0)])


def _platform_and_dt(
    cfg_or_platform: CellConfig | PosePlatform, dt: float | None
) -> tuple[PosePlatform, float]:
    if isinstance(cfg_or_platform, CellConfig):
        return PosePlatform.from_config(cfg_or_platform), dt or cfg_or_platform.cycle_s
    return cfg_or_platform, dt or 0.002


def plan_move(
    cfg_or_platform: CellConfig | PosePlatform, q_start, pose_goal, dt: float | None = None
) -> Plan:
    """Jerk-limited move from rest at axis vector `q_start` to rest at target pose `pose_goal` (frame A).

    The goal's IK is checked against every limit first (an error names the axis); then as
    plan_joint_move.
    """
    platform, dt = _platform_and_dt(cfg_or_platform, dt)
    return plan_joint_move(platform, q_start, platform.inverse(np.asarray(pose_goal, dtype=float)), dt)


def plan_joint_move(
    cfg_or_platform: CellConfig | PosePlatform, q_start, q_goal, dt: float | None = None
) -> Plan:
    """Jerk-limited move from rest at axis vector `q_start` to rest at axis vector `q_goal`.

    All axes start and stop together (Ruckig, time synchronization) and stay within the configured
    vmax and jmax and STOP_SHARE of amax (Limits.stoppable: a stop may begin in any cycle); the
    path in between is a straight-ish line in axis space, not in Cartesian space (there is no
    corridor: the plan's `path` is its own FK), inside the box between the two ends and so inside
    the limits of both. dt defaults to the config's cycle (2 ms for a bare PosePlatform). The
    daemon's moves, the approach to a path and the rejoin after a fault use it.
    """
    platform, dt = _platform_and_dt(cfg_or_platform, dt)
    q_start = np.asarray(q_start, dtype=float)
    if q_start.shape != (5,) or not np.isfinite(q_start).all():
        raise TrajectoryError(f"q_start must be 5 finite axis values, got {q_start!r}")
    platform.joints.check(q_start)
    q_goal = np.asarray(q_goal, dtype=float)
    platform.joints.check(q_goal)
    limits = Limits.stoppable(platform.joints)
    inp = InputParameter(5)
    inp.current_position = q_start.tolist()
    inp.target_position = q_goal.tolist()
    # a hair under the limits: the samples' finite differences then stay under them after round-off
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = (r.tolist() for r in limits.rates * (1 - 1e-5))
    trajectory = Trajectory(5)
    result = Ruckig(5).calculate(inp, trajectory)
    if result not in (Result.Working, Result.Finished):
        raise TrajectoryError(f"Ruckig could not plan the move: {result}")
    count = max(2, int(np.ceil(trajectory.duration / dt)) + 1)
    q = np.array([trajectory.at_time(min(k * dt, trajectory.duration))[0] for k in range(count)])
    q[-1] = q_goal
    pose = platform.forward(q)
    progress = np.linspace(0.0, 1.0, count)
    return make_plan(platform, q, dt, pose, progress, np.zeros(1), limits, np.inf)
