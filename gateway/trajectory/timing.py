"""Time parameterization of the standard path: per-cycle axis targets within vmax, amax and jmax.

Pipeline (each step a library made for it, each result checked):

1. Geometry. The file's points are joined by a cubic spline in frame B (z and alpha as functions of
   x), sampled every <= 5 mm, carried into A (eq. 9) and through inverse kinematics. The axis-space
   path q(s) is the cubic spline through those IK points over s, the velocity-normalized axis arc
   length (ds = |dq / vmax|), so one unit of s is about one second at full speed on every axis.
   Following q(s) keeps the target on the Cartesian path up to the spline's chord error, whatever the
   timing: the corridor is a property of the geometry, and it is verified by FK of every target.
2. Time-optimal velocity profile: TOPP-RA (toppra) under every axis's velocity and acceleration
   limits in axis space (Z and pitch are nonlinear in the sliders, so Cartesian limits would be
   wrong). TOPP-RA is provably time-optimal for these constraints and solves one small LP per
   grid point, which is why it is fast enough for a 3 m path.
3. Jerk. TOPP-RA's profile is bang-bang in acceleration (infinite jerk at switches). A moving-average
   (FIR) filter of width tau on the path position turns a trapezoidal velocity profile into the
   jerk-limited double-S profile (Biagiotti and Melchiorri): each axis's filtered jerk is
   (a(t) - a(t - tau)) / tau for its raw acceleration a, so tau is the shortest of amax/jmax ..
   2 amax/jmax (a start from rest .. a full reversal) for which those differences, taken on the raw
   profile, fit in jmax. It keeps rest at both ends and the path's end point, stays on the path (it
   only re-times s), and costs tau of duration (the price any jerk limit charges).
4. Check. Finite differences of the sampled targets against the limits; where the filter's rounding
   or the path's curvature terms (q'' s'^2, q''' s'^3) push an axis over, the velocity limit is
   lowered locally and steps 2-4 repeat (a few rounds at most).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np
import toppra
import toppra.algorithm
import toppra.constraint
from ruckig import InputParameter, Ruckig, Trajectory
from scipy.interpolate import CubicSpline
from scipy.ndimage import maximum_filter1d
from scipy.spatial import cKDTree

from gateway.config import AXIS_NAMES, CellConfig
from gateway.kinematics import KinematicsError, PosePlatform

from .check import TOLERANCE, Limits, differences, peak_ratios, require_within, sample_excess
from .errors import TrajectoryError
from .path import load_path, nacelle_transform, path_in_A
from .plan import Plan

Progress = Callable[[float, str], None]

DENSE_STEP_MM = 5.0
GRID_POINTS = 1200
MAX_ROUNDS = 8
_SHRINK = 0.995  # aim a little under the limit when lowering the speed locally

# toppra logs every solve at INFO/DEBUG; the daemon's log wants only its warnings
logging.getLogger("toppra").setLevel(logging.WARNING)


def plan_path(cfg: CellConfig, path_B=None, progress: Progress | None = None) -> Plan:
    """Plan the standard path (or `path_B`: an (M, 3) array [x_mm, z_mm, alpha_deg] or a file).

    Raises PathError for a malformed path, KinematicsError naming the point and axis for an
    unreachable one, TrajectoryError for limits that cannot be met.
    """
    say = progress or (lambda fraction, message: None)
    say(0.0, "reading the path")
    platform = PosePlatform.from_config(cfg)
    ref, roll, q_path = reachable_path(platform, load_path(cfg, path_B), nacelle_transform(cfg))
    t = cfg.trajectory
    limits = Limits.of(platform.joints, (t.velocity_fraction, t.acceleration_fraction, t.jerk_fraction))
    s_path = path_parameter(q_path, limits)
    geometry = toppra.SplineInterpolator(s_path, q_path)  # the cubic spline q(s) through the IK points
    s = retime(geometry, cfg.cycle_s, limits, t.max_duration_s, say)
    say(0.95, "checking the plan")
    q = geometry(s)
    return make_plan(platform, q, cfg.cycle_s, ref, s / s_path[-1], roll, limits, t.corridor_mm)


def reachable_path(
    platform: PosePlatform, path_B: np.ndarray, A_T_B: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The dense reference path in A (K, 5), its leftover roll (K,) and its axis values (K, 5).

    The file's own points are checked first, so an unreachable one is named by its index in the
    file (and its axis); then the spline between them.
    """
    platform.inverse(path_in_A(path_B, A_T_B)[0])  # KinematicsError names the point and the axis
    xs, ref, roll = dense_path(path_B, A_T_B)
    try:
        return ref, roll, platform.inverse(ref)
    except KinematicsError as exc:
        if exc.index is None:
            raise
        i = int(np.searchsorted(path_B[:, 0], xs[exc.index])) - 1
        what = str(exc).rsplit(" (point", 1)[0]
        raise KinematicsError(f"between path points {i} and {i + 1}: {what}", axis=exc.axis) from exc


def dense_path(path_B: np.ndarray, A_T_B: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x_B (K,), the Cartesian reference path in A (K, 5) every <= DENSE_STEP_MM of x_B, its roll (K,).

    The path between the file's points is the cubic spline through them (z and alpha over x).
    """
    x = path_B[:, 0]
    n = max(len(x), int(np.ceil((x[-1] - x[0]) / DENSE_STEP_MM)) + 1)
    xs = np.linspace(x[0], x[-1], n)
    dense = np.column_stack([xs, CubicSpline(x, path_B[:, 1:])(xs)])
    return (xs, *path_in_A(dense, A_T_B))


def path_parameter(q_path: np.ndarray, limits: Limits) -> np.ndarray:
    """s at each path point: the cumulative velocity-normalized axis distance |dq / vmax| (s)."""
    steps = np.linalg.norm(np.diff(q_path, axis=0) / limits.vmax, axis=1)
    if (steps <= 0).any():
        raise TrajectoryError(f"path points {int(np.flatnonzero(steps <= 0)[0])} and the next coincide")
    return np.concatenate([[0.0], np.cumsum(steps)])


def retime(
    geometry: toppra.SplineInterpolator,
    dt: float,
    limits: Limits,
    max_duration_s: float,
    say: Progress,
) -> np.ndarray:
    """Path parameter s at every cycle: TOPP-RA, FIR jerk filter, local slow-down until within limits."""
    grid = np.linspace(0.0, geometry.ss_waypoints[-1], GRID_POINTS)
    scale = np.ones(GRID_POINTS)
    min_taps = 1
    for round_ in range(MAX_ROUNDS):
        say(0.1 + 0.8 * round_ / MAX_ROUNDS, f"time-optimal profile, round {round_ + 1}")
        sd = _toppra_profile(geometry, grid, scale, limits)
        s_raw = _sample(grid, sd, dt, max_duration_s)
        taps = max(min_taps, _filter_taps(geometry(s_raw), dt, limits))
        s = _fir(s_raw, taps)
        q = geometry(s)
        excess = sample_excess(q, dt, limits)
        if excess.max() <= 1.0 + TOLERANCE:
            return s
        jerk = peak_ratios(q, dt, limits)[2].max()
        if jerk > 1.0 + TOLERANCE:  # the filter's jerk goes as 1/tau: widen it (and slow down below)
            min_taps = int(np.ceil(taps * jerk / _SHRINK))
        # lower the speed wherever the targets within the filter's reach are over the limit
        reach = maximum_filter1d(excess, size=4 * taps + 1)
        at = np.clip(np.searchsorted(s, grid), 0, len(s) - 1)
        scale = np.where(reach[at] > 1.0, scale * _SHRINK / reach[at], scale)
    ratios = peak_ratios(q, dt, limits)
    r, j = np.unravel_index(int(np.argmax(ratios)), ratios.shape)
    raise TrajectoryError(
        f"cannot keep axis {AXIS_NAMES[j]} within its limits on this path after {MAX_ROUNDS} rounds "
        f"(at {ratios[r, j]:.3f} times its {('velocity', 'acceleration', 'jerk')[r]} limit)"
    )


def _toppra_profile(
    path: toppra.SplineInterpolator, grid: np.ndarray, scale: np.ndarray, limits: Limits
) -> np.ndarray:
    """sd (path speed) at the grid points, time-optimal from rest to rest (TOPP-RA)."""
    vel = toppra.constraint.JointVelocityConstraintVarying(
        lambda s: np.outer(limits.vmax * np.interp(s, grid, scale), [-1.0, 1.0])
    )
    acc = toppra.constraint.JointAccelerationConstraint(
        np.outer(limits.amax, [-1.0, 1.0]),
        discretization_scheme=toppra.constraint.DiscretizationType.Interpolation,
    )
    algo = toppra.algorithm.TOPPRA([vel, acc], path, gridpoints=grid, parametrizer="ParametrizeConstAccel")
    _, sd, _ = algo.compute_parameterization(0.0, 0.0)
    if sd is None or not np.isfinite(sd).all():
        raise TrajectoryError("no time parameterization meets the velocity and acceleration limits")
    return np.maximum(sd, 0.0)


def _sample(grid: np.ndarray, sd: np.ndarray, dt: float, max_duration_s: float) -> np.ndarray:
    """s at t = k dt for the piecewise constant-acceleration profile sd(grid), held at the end."""
    ds = np.diff(grid)
    mean = sd[:-1] + sd[1:]
    if (mean <= 0).any():
        raise TrajectoryError("the limits stop the path in the middle (zero speed at an interior point)")
    seg_t = 2.0 * ds / mean
    t0 = np.concatenate([[0.0], np.cumsum(seg_t)])
    if t0[-1] > max_duration_s:
        raise TrajectoryError(
            f"the limits make the path take {t0[-1]:.0f} s, "
            f"beyond trajectory.max_duration_s = {max_duration_s:g} s"
        )
    t = np.arange(int(np.ceil(t0[-1] / dt)) + 1) * dt
    i = np.clip(np.searchsorted(t0, t, side="right") - 1, 0, len(ds) - 1)
    tau = np.minimum(t - t0[i], seg_t[i])
    sdd = (sd[i + 1] ** 2 - sd[i] ** 2) / (2.0 * ds[i])
    return np.minimum(grid[i] + sd[i] * tau + 0.5 * sdd * tau**2, grid[-1])


def _filter_taps(q_raw: np.ndarray, dt: float, limits: Limits) -> int:
    """Shortest FIR width (samples) that brings the raw profile's acceleration steps within jmax."""
    a = differences(q_raw, dt)[1]
    shortest = max(1, int(np.ceil(np.max(limits.amax / limits.jmax) / dt)))
    for taps in np.unique(np.ceil(shortest * np.linspace(1.0, 2.0, 11)).astype(int)):
        a_ext = np.concatenate([np.zeros((taps, a.shape[1])), a])  # at rest before the profile
        if (np.abs(a_ext[taps:] - a_ext[:-taps]).max(axis=0) / (taps * dt) <= _SHRINK * limits.jmax).all():
            return int(taps)
    return 2 * shortest


def _fir(s_raw: np.ndarray, taps: int) -> np.ndarray:
    """Moving average of `taps` samples of s (held at 0 before and at the end after): the jerk filter."""
    extended = np.concatenate([s_raw, np.full(taps - 1, s_raw[-1])])
    s = np.convolve(extended, np.ones(taps) / taps)[: len(extended)]
    s[-1] = s_raw[-1]  # exact end point despite the summation round-off
    return np.maximum.accumulate(s)


def make_plan(
    platform: PosePlatform,
    q: np.ndarray,
    dt: float,
    path: np.ndarray,
    progress: np.ndarray,
    roll: np.ndarray,
    limits: Limits,
    corridor_mm: float,
    *,
    check: Limits | None = None,
    before: np.ndarray | None = None,
    correction: np.ndarray | None = None,
    settled_index: int = 0,
    deviation: float | None = None,
    pose: np.ndarray | None = None,
) -> Plan:
    """Check targets (limits by finite differences, travel, corridor by FK) and wrap them in a Plan.

    `limits` are the plan's nominal limits; the targets are checked against `check` (default: the
    same), with `before` the targets streamed before them (see check.differences). `deviation`, if
    known, is the corridor deviation from settled_index on (else it is measured by FK); `pose`, if
    known, is FK(q) (else it is computed).
    """
    require_within(q, dt, check or limits, before)
    platform.joints.check(q)
    pose = platform.forward(q) if pose is None else pose
    if deviation is None:
        deviation = corridor_deviation(pose[settled_index:, :3], path[:, :3])
    if deviation > corridor_mm:
        raise TrajectoryError(
            f"the targets leave the path by {deviation:.4f} mm, "
            f"beyond trajectory.corridor_mm = {corridor_mm:g}"
        )
    return Plan(
        dt=dt,
        t=np.arange(len(q)) * dt,
        pose=pose,
        q=q,
        counts=platform.joints.to_counts(q),
        qd=np.gradient(q, dt, axis=0),
        progress=progress,
        path=path,
        roll_deg=float(np.abs(roll).max()),
        limits=limits,
        full_limits=Limits.stoppable(platform.joints),
        platform=platform,
        correction=np.eye(4) if correction is None else np.asarray(correction, dtype=float),
        settled_index=settled_index,
        corridor_mm=deviation,
        corridor_limit_mm=corridor_mm,
        history=None if before is None else np.asarray(before, dtype=float)[-3:],
    )


def corridor_deviation(points: np.ndarray, path_xyz: np.ndarray) -> float:
    """Largest distance (mm) of points (N, 3) from the polyline through path_xyz (K, 3)."""
    if len(points) == 0:
        return 0.0
    a, b = path_xyz[:-1], path_xyz[1:]
    ab = b - a
    length2 = np.maximum((ab**2).sum(axis=1), 1e-300)
    # candidate segments: the two beside the nearest path vertex
    k = _nearest_vertex(points, path_xyz)
    best = np.full(len(points), np.inf)
    for seg in (np.clip(k - 1, 0, len(ab) - 1), np.clip(k, 0, len(ab) - 1)):
        u = np.clip(((points - a[seg]) * ab[seg]).sum(axis=1) / length2[seg], 0.0, 1.0)
        d = np.linalg.norm(points - (a[seg] + u[:, None] * ab[seg]), axis=1)
        best = np.minimum(best, d)
    return float(best.max())


def _nearest_vertex(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    return cKDTree(vertices).query(points)[1]


def duration_lower_bound(cfg: CellConfig, path_B=None) -> dict[str, float]:
    """A lower bound (s) on the duration of any plan of the path within the configured axis limits.

    velocity_s: along the path an axis j moves |dq_j/ds| per unit of s and cannot exceed vmax_j, so the
      path speed is at most min_j vmax_j / |dq_j/ds| and T >= integral of max_j |dq_j/ds| / vmax_j ds
      (every axis's full vmax, infinite acceleration and jerk).
    axis_s: each axis alone must go from its first to its last value from rest to rest within its own
      vmax, amax and jmax; Ruckig gives that time-optimal jerk-limited time exactly; T >= the longest.
    lower_bound_s = max of the two. It ignores the limit fractions the plan keeps free for corrections,
    so a plan using fraction f of vmax cannot get below about 1/f of it.
    """
    platform = PosePlatform.from_config(cfg)
    _, _, q_path = reachable_path(platform, load_path(cfg, path_B), nacelle_transform(cfg))
    full = Limits.of(platform.joints)
    s_path = path_parameter(q_path, full)
    s = np.linspace(0.0, s_path[-1], 50 * len(s_path))
    rate = (np.abs(CubicSpline(s_path, q_path)(s, 1)) / full.vmax).max(axis=1)
    velocity_s = float(np.sum(0.5 * (rate[1:] + rate[:-1]) * np.diff(s)))
    axis_s = max(_rest_to_rest_time(q_path[0, j], q_path[-1, j], full.rates[:, j]) for j in range(5))
    return {"velocity_s": velocity_s, "axis_s": axis_s, "lower_bound_s": max(velocity_s, axis_s)}


def _rest_to_rest_time(start: float, goal: float, rates: np.ndarray) -> float:
    """Ruckig's time-optimal jerk-limited rest-to-rest duration of one axis, s."""
    inp = InputParameter(1)
    inp.current_position, inp.target_position = [float(start)], [float(goal)]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = ([float(r)] for r in rates)
    trajectory = Trajectory(1)
    Ruckig(1).calculate(inp, trajectory)
    return float(trajectory.duration)
