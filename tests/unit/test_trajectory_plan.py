"""The standard plan, checked from the outside: finite differences of the per-cycle targets (not the
planner's bookkeeping), the corridor by FK against the path file carried into A by hand (eq. 9),
rest at both ends, the final pose, and the CSV/plot of `cellgate plan`."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from cellgate.main import main
from gateway.config import AXIS_NAMES
from gateway.kinematics import PosePlatform
from gateway.trajectory import plan_path, read_path

TOL = 1e-6  # relative: round-off of third differences of float64 targets (and of 12-decimal CSV values)
BRIEF_COLUMNS = (
    "t_s,x_mm,y_mm,z_mm,pitch_deg,yaw_deg,X,Y,B1,B2,C,X_counts,Y_counts,B1_counts,B2_counts,C_counts"
)


def fd_peaks(q: np.ndarray, dt: float) -> np.ndarray:
    """Independent checker: (3, 5) peak |velocity|, |acceleration|, |jerk| by plain finite differences,
    with the first and last target held for 3 cycles on either side (the drive holds position)."""
    q = np.vstack([q[:1], q[:1], q[:1], q, q[-1:], q[-1:], q[-1:]])
    out = []
    for order in (1, 2, 3):
        out.append(np.abs(np.diff(q, n=order, axis=0)).max(axis=0) / dt**order)
    return np.array(out)


def limits_of(cfg) -> np.ndarray:
    return np.array([[cfg.axes[n].vmax for n in AXIS_NAMES], [cfg.axes[n].amax for n in AXIS_NAMES],
                     [cfg.axes[n].jmax for n in AXIS_NAMES]])  # fmt: skip


def path_in_A_by_hand(cfg) -> np.ndarray:
    """Target-centre positions of the path file's points in A: A_i = A_T_B * B_i, written out."""
    path = read_path(cfg.resolve(cfg.trajectory.path))
    b = math.radians(cfg.trajectory.nacelle.beta_deg)
    ox, oy, oz = cfg.trajectory.nacelle.position_mm
    x, z = path[:, 0], path[:, 1]
    return np.column_stack([ox + math.cos(b) * x, oy + math.sin(b) * x, oz + z])


def distance_to_polyline(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    a, ab = vertices[:-1], np.diff(vertices, axis=0)
    best = np.full(len(points), np.inf)
    for chunk in np.array_split(np.arange(len(points)), 20):
        p = points[chunk, None, :]
        u = np.clip(((p - a) * ab).sum(-1) / (ab**2).sum(-1), 0, 1)
        d = np.linalg.norm(p - (a + u[..., None] * ab), axis=-1).min(axis=1)
        best[chunk] = d
    return best


@pytest.fixture(scope="module")
def plan(cfg):
    return plan_path(cfg)


def test_every_axis_within_its_limits_by_finite_differences(plan, cfg):
    peaks = fd_peaks(np.asarray(plan.q), plan.dt)
    assert (peaks <= limits_of(cfg) * (1 + TOL)).all(), peaks / limits_of(cfg)
    # and within the share the plan keeps free for corrections
    t = cfg.trajectory
    share = np.array([[t.velocity_fraction], [t.acceleration_fraction], [t.jerk_fraction]])
    assert (peaks <= limits_of(cfg) * share * (1 + TOL)).all()
    # the limits do bind: X cruises at its velocity share (the plan is as fast as allowed)
    assert peaks[0, 0] > 0.99 * share[0, 0] * cfg.axes.X.vmax


def test_travel_limits_and_counts(plan, cfg):
    platform = PosePlatform.from_config(cfg)
    platform.joints.check(np.asarray(plan.q))
    cpu = np.array([cfg.axes[n].counts_per_unit for n in AXIS_NAMES])
    assert plan.counts.dtype == np.int64
    assert np.array_equal(plan.counts, np.rint(plan.q * cpu).astype(np.int64))


def test_target_stays_in_the_corridor(plan, cfg):
    platform = PosePlatform.from_config(cfg)
    xyz = platform.forward(np.asarray(plan.q))[:, :3]
    d = distance_to_polyline(xyz, path_in_A_by_hand(cfg))
    assert d.max() <= cfg.trajectory.corridor_mm
    assert np.allclose(plan.pose, platform.forward(np.asarray(plan.q)))


def test_rest_at_both_ends_and_final_pose(plan, cfg):
    q, dt = np.asarray(plan.q), plan.dt
    jmax = limits_of(cfg)[2]
    # from and to rest: the first and last steps hold no more than a cycle or two of jerk
    v = np.diff(q, axis=0) / dt
    assert (np.abs(v[0]) <= jmax * dt**2).all() and (np.abs(v[-1]) <= jmax * dt**2).all()
    a = np.diff(q, n=2, axis=0) / dt**2
    assert (np.abs(a[0]) <= 2 * jmax * dt).all() and (np.abs(a[-1]) <= 2 * jmax * dt).all()
    ends = path_in_A_by_hand(cfg)[[0, -1]]
    assert np.allclose(plan.pose[0, :3], ends[0], atol=1e-9)
    assert np.allclose(plan.pose[-1, :3], ends[1], atol=1e-9)
    # pitch at the end equals the path's last alpha (beta = 0: pitch = alpha, yaw = 0)
    path = read_path(cfg.resolve(cfg.trajectory.path))
    assert plan.pose[-1, 3] == pytest.approx(path[-1, 2], abs=1e-9)
    assert plan.progress[0] == 0.0 and plan.progress[-1] == pytest.approx(1.0)
    assert (np.diff(plan.progress) >= 0).all()


def test_plan_is_immutable_indexable_data(plan):
    assert len(plan) == len(plan.t) == len(plan.q) == len(plan.counts)
    assert plan.duration == pytest.approx(plan.t[-1]) and plan.t[0] == 0.0
    assert np.allclose(np.diff(plan.t), plan.dt)
    with pytest.raises(ValueError):
        plan.q[0, 0] = 1.0
    k = len(plan) // 3
    assert np.allclose(plan.pose_at(plan.t[k]), plan.pose[k])
    mid = plan.pose_at(plan.t[k] + 0.5 * plan.dt)
    assert np.allclose(mid, 0.5 * (plan.pose[k] + plan.pose[k + 1]))


def test_yawed_nacelle_turns_the_path_and_reports_roll(cfg):
    yawed = cfg.model_copy(
        update={"trajectory": cfg.trajectory.model_copy(
            update={"nacelle": cfg.trajectory.nacelle.model_copy(update={"beta_deg": 0.5})})}
    )  # fmt: skip
    plan = plan_path(yawed)
    assert plan.pose[-1, 4] == pytest.approx(0.5, abs=1e-9)  # yaw follows beta (pitch 0 at the end)
    # with pitch along the path and beta != 0, RotZ(beta) RotY(alpha) is not RotY RotZ: a roll is left
    assert 0.0 < plan.roll_deg < 0.05
    assert fd_peaks(np.asarray(plan.q), plan.dt)[0, 1] > 0  # Y moves now


def test_cli_plan_writes_the_brief_columns_and_a_plot(tmp_path, cfg, capsys):
    out, png = tmp_path / "plan.csv", tmp_path / "plan.png"
    assert main(["plan", "--out", str(out), "--plot", str(png), "--json"]) == 0
    summary = capsys.readouterr().out
    assert '"duration_ratio"' in summary
    with out.open() as fh:
        header = next(csv.reader(fh))
    assert ",".join(header[:16]) == BRIEF_COLUMNS
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    q = data[:, 6:11]
    peaks = fd_peaks(q, float(data[1, 0] - data[0, 0]))
    assert (peaks <= limits_of(cfg) * (1 + TOL)).all(), peaks / limits_of(cfg)
    cpu = np.array([cfg.axes[n].counts_per_unit for n in AXIS_NAMES])
    assert np.array_equal(data[:, 11:16], np.rint(q * cpu))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
