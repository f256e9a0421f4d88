"""Replanning after a correction and point-to-point moves, checked on the stream the drive would see:
the old plan up to the switch followed by the new one, by plain finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gateway.config import AXIS_NAMES
from gateway.kinematics import KinematicsError, PosePlatform
from gateway.trajectory import TrajectoryError, plan_move, plan_path, replan
from gateway.trajectory.path import homogeneous, pose_transforms

TOL = 1e-6


def limits_of(cfg) -> np.ndarray:
    return np.array([[cfg.axes[n].vmax for n in AXIS_NAMES], [cfg.axes[n].amax for n in AXIS_NAMES],
                     [cfg.axes[n].jmax for n in AXIS_NAMES]])  # fmt: skip


def fd(q: np.ndarray, dt: float) -> list[np.ndarray]:
    q = np.vstack([q[:1], q[:1], q[:1], q, q[-1:], q[-1:], q[-1:]])
    return [np.diff(q, n=k, axis=0) / dt**k for k in (1, 2, 3)]


@pytest.fixture(scope="module")
def plan(cfg):
    return plan_path(cfg)


def about(point, rotation: Rotation, shift=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A rigid correction turning by `rotation` about `point`, then shifting by `shift` (frame A)."""
    point = np.array(point, dtype=float)
    return homogeneous(rotation, point - rotation.apply(point) + np.asarray(shift))


@pytest.mark.parametrize("share", [0.1, 0.5, 0.93])
def test_corrected_replan_is_continuous_and_within_limits(plan, cfg, share):
    k = int(share * len(plan))
    T = about(plan.pose[k, :3], Rotation.from_euler("zy", [0.3, 0.2], degrees=True), (0.0, 3.0, -2.0))
    new = replan(plan, k, T)
    assert new.t[0] == 0.0 and np.array_equal(new.q[0], plan.q[k])
    stream = np.vstack([plan.q[:k], new.q])
    v, a, j = fd(stream, plan.dt)
    for rate, lim in zip((v, a, j), limits_of(cfg)):
        assert (np.abs(rate).max(axis=0) <= lim * (1 + TOL)).all()
    # no step across the switch: velocity and acceleration change by at most one cycle of jerk/accel
    s = k + 3  # index of the switch in the padded differences
    lim = limits_of(cfg)
    assert (np.abs(v[s] - v[s - 1]) <= lim[1] * plan.dt * (1 + TOL)).all()
    assert (np.abs(a[s] - a[s - 1]) <= lim[2] * plan.dt * (1 + TOL)).all()
    # after the blend the target follows the corrected path: T applied to the old targets
    n = new.settled_index
    assert 0 < n < len(new)
    old_tail = plan.pose[k + n :]
    moved = (T @ pose_transforms(old_tail))[:, :3, 3]
    assert np.allclose(new.pose[n : n + len(old_tail), :3], moved, atol=1e-6)
    # ends at rest at the corrected final pose
    assert np.allclose(new.pose[-1, :3], (T @ pose_transforms(plan.pose[-1]))[:3, 3], atol=1e-6)
    assert np.allclose(new.correction, T)


def test_two_corrections_compose(plan):
    k = len(plan) // 4
    T1 = about(plan.pose[k, :3], Rotation.from_euler("z", 0.2, degrees=True))
    first = replan(plan, k, T1)
    m = first.settled_index + 100
    T2 = homogeneous(Rotation.identity(), [0.0, -1.0, 0.5])
    second = replan(first, m, T2)
    assert np.allclose(second.correction, T2 @ T1)
    assert np.allclose(second.path[:, :3], (T2 @ T1 @ pose_transforms(plan.path))[:, :3, 3], atol=1e-6)


def test_correction_as_rotation_and_translation_pair(plan):
    k = len(plan) // 2
    R, p = Rotation.from_euler("z", 0.1, degrees=True), np.array([0.0, 1.0, 0.0])
    a = replan(plan, k, (R, p))
    b = replan(plan, k, homogeneous(R, p))
    assert np.array_equal(a.q, b.q)


def test_a_correction_at_the_very_end_blends_from_rest(plan, cfg):
    k = len(plan) - 1
    new = replan(plan, k, homogeneous(Rotation.identity(), [0.0, 2.0, 0.0]))
    v = fd(np.vstack([plan.q, new.q]), plan.dt)[0]
    assert (np.abs(v).max(axis=0) <= limits_of(cfg)[0] * (1 + TOL)).all()
    assert new.pose[-1, 1] == pytest.approx(plan.pose[-1, 1] + 2.0, abs=1e-9)


@pytest.mark.parametrize(
    "correction, message",
    [
        (np.diag([2.0, 1.0, 1.0, 1.0]), "rigid"),
        (np.eye(3), "4x4"),
        (np.full((4, 4), np.nan), "finite"),
        ((np.eye(3), [0, 0, 0]), "Rotation"),
    ],
)
def test_bad_corrections_are_refused(plan, correction, message):
    with pytest.raises(TrajectoryError, match=message):
        replan(plan, 10, correction)


def test_replan_index_outside_the_plan(plan):
    with pytest.raises(TrajectoryError, match="outside the plan"):
        replan(plan, len(plan), np.eye(4))


def test_a_correction_beyond_the_workspace_names_the_axis(plan):
    with pytest.raises(KinematicsError) as exc:
        replan(plan, 100, homogeneous(Rotation.identity(), [0.0, 0.0, 500.0]))
    assert exc.value.axis in ("B1", "B2")


def test_plan_move_rest_to_rest_within_limits(cfg):
    platform = PosePlatform.from_config(cfg)
    q0 = np.array([0.0, -50.0, 100.0, 120.0, -2.0])
    goal = np.array([1800.0, 40.0, 1070.0, 0.8, 1.5])
    move = plan_move(cfg, q0, goal)
    assert np.array_equal(move.q[0], q0)
    assert np.allclose(platform.forward(move.q[-1]), goal, atol=1e-9)
    for rate, lim in zip(fd(np.asarray(move.q), move.dt), limits_of(cfg)):
        assert (np.abs(rate).max(axis=0) <= lim * (1 + TOL)).all()
    # time-synchronized: every moving axis is still moving until the end
    assert np.abs(np.diff(move.q[-50:], axis=0)).max() > 0
    # the same move from a bare platform (dt given)
    again = plan_move(platform, q0, goal, dt=cfg.cycle_s)
    assert np.allclose(again.q, move.q)


def test_plan_move_refuses_bad_input(cfg):
    with pytest.raises(TrajectoryError, match="q_start"):
        plan_move(cfg, [0.0, 0.0, np.nan, 0.0, 0.0], [1600.0, 0.0, 1000.0, 0.0, 0.0])
    with pytest.raises(KinematicsError):
        plan_move(cfg, [0.0, 0.0, 100.0, 100.0, 0.0], [1600.0, 0.0, 5000.0, 0.0, 0.0])


def test_replan_right_after_a_replan_keeps_the_history(plan, cfg):
    """A second replan from sample 1 of a replanned plan checks continuity against the first plan's
    targets (Plan.history), not against a rest that never happened."""
    k = len(plan) // 3
    first = replan(plan, k, homogeneous(Rotation.identity(), [0.0, 0.5, 0.0]))
    assert np.array_equal(first.history, plan.q[k - 3 : k])
    second = replan(first, 1, homogeneous(Rotation.identity(), [0.0, 0.0, 0.3]))
    stream = np.vstack([plan.q[:k], first.q[:1], second.q])
    for rate, lim in zip(fd(stream, plan.dt), limits_of(cfg)):
        assert (np.abs(rate).max(axis=0) <= lim * (1 + TOL)).all()
