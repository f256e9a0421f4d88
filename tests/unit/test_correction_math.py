"""Online correction math: the deviation at the image's stamp, every rejection reason, the bounds,
and the closed loop on exact measurements (one correction puts the path on the true nacelle axis)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from gateway.correction import Measurement, evaluate, scaled, step_size
from gateway.trajectory import plan_path, replan
from gateway.trajectory.path import homogeneous, nacelle_transform, pose_transforms

START = 1000.0  # clock time at which plan sample 0 was commanded


@pytest.fixture(scope="module")
def cfg(cfg):
    """The default cell deciding on each measurement alone (agree_count 1): the agreement of
    consecutive measurements is tested on its own below."""
    return cfg.model_copy(update={"correction": cfg.correction.model_copy(update={"agree_count": 1})})


@pytest.fixture(scope="module")
def plan(cfg):
    return plan_path(cfg)


def true_nacelle(cfg, yaw=0.3, pitch=0.2, shift=(0.0, 3.0, -2.0)) -> np.ndarray:
    """A calibration error in B: the true nacelle frame is A_T_B * E."""
    return nacelle_transform(cfg) @ homogeneous(Rotation.from_euler("ZY", [yaw, pitch], degrees=True), shift)


def seen(plan, N_true, k: int, start: float = START, roll=None) -> Measurement:
    """What the camera reports for the target at plan sample k: its pose in the true nacelle frame."""
    B = np.linalg.inv(N_true) @ pose_transforms(plan.pose[k])
    d = B[:3, 0]
    msg = {
        "stamp": start + plan.t[k],
        "seq": 1,
        "position_mm": B[:3, 3].tolist(),
        "rpy_deg": [
            roll,
            math.degrees(math.atan2(-d[2], math.hypot(d[0], d[1]))),
            math.degrees(math.atan2(d[1], d[0])),
        ],
        "valid": True,
    }
    return Measurement.from_message(msg)


def test_exact_measurement_gives_the_calibration_error(plan, cfg):
    N, N_true = nacelle_transform(cfg), true_nacelle(cfg)
    k = 400
    m = seen(plan, N_true, k)
    d = evaluate(m, plan, START, m.stamp + 0.1, cfg)
    assert d.accepted and d.reason == "accepted", d.reason
    # nT = N_true N^-1, up to the roll about the engine axis that neither the camera nor the platform
    # has (the twist part of the calibration error): the same on every point of the path
    exact = N_true @ np.linalg.inv(N)
    assert np.allclose(d.correction[:3, :3], exact[:3, :3], atol=5e-5)
    points = np.column_stack([plan.path[:, :3], np.ones(len(plan.path))])
    assert np.abs((points @ d.correction.T - points @ exact.T)[:, :3]).max() < 1e-3
    assert d.index == k
    assert d.deviation_mm == pytest.approx(np.linalg.norm([0.0, 3.0, -2.0]), rel=0.05)


def test_one_correction_puts_the_end_on_the_true_axis(plan, cfg):
    N_true = true_nacelle(cfg)
    k = 300
    m = seen(plan, N_true, k)
    d = evaluate(m, plan, START, m.stamp + 0.05, cfg)
    now_index = k + 20  # the decision is applied a little after the stamp
    new = replan(plan, now_index, d.correction)
    end_in_true_B = np.linalg.inv(N_true) @ pose_transforms(new.pose[-1])
    path_end = np.array([3000.0, 0.0, 0.0])  # standard path's last point (x, y, z) in B
    assert np.linalg.norm(end_in_true_B[:3, 3] - path_end) < 1e-3
    assert np.allclose(end_in_true_B[:3, 0], [1.0, 0.0, 0.0], atol=1e-7)
    # the next measurement, after the blend, is below threshold
    start2 = START + plan.t[now_index]
    k2 = new.settled_index + 500
    m2 = seen(new, N_true, k2, start2)
    d2 = evaluate(m2, new, start2, m2.stamp + 0.05, cfg)
    assert not d2.accepted and d2.reason.startswith("below threshold")


def test_deviation_is_taken_at_the_stamp_not_at_arrival(plan, cfg):
    """A perfect nacelle: the measurement shows the planned pose at its stamp; arriving 0.4 s later
    (while the target moved 20 mm) it must still read as no deviation."""
    N = nacelle_transform(cfg)
    k = len(plan) // 2
    m = seen(plan, N, k)
    d = evaluate(m, plan, START, m.stamp + 0.4, cfg)
    assert d.reason.startswith("below threshold") and d.deviation_mm < 1e-6
    # between two samples: the planned pose is interpolated at the stamp
    half = Measurement(m.stamp + 0.5 * plan.dt, *_fields(plan, N, k, 0.5))
    assert evaluate(half, plan, START, half.stamp, cfg).deviation_mm < 1e-4


def _fields(plan, N, k, w):
    pose = (1 - w) * plan.pose[k] + w * plan.pose[k + 1]
    B = np.linalg.inv(N) @ pose_transforms(pose)
    d = B[:3, 0]
    return (
        tuple(B[:3, 3]),
        math.degrees(math.atan2(-d[2], math.hypot(d[0], d[1]))),
        math.degrees(math.atan2(d[1], d[0])),
    )


def test_roll_is_ignored(plan, cfg):
    N_true = true_nacelle(cfg)
    a = evaluate(seen(plan, N_true, 500, roll=None), plan, START, START + plan.t[500], cfg)
    b = evaluate(seen(plan, N_true, 500, roll=7.0), plan, START, START + plan.t[500], cfg)
    assert np.array_equal(a.correction, b.correction)


@pytest.mark.parametrize(
    "change, now_offset, reason",
    [
        ({"valid": False}, 0.0, "invalid: the vision flagged"),
        ({"pitch_deg": math.nan}, 0.0, "invalid: non-finite"),
        ({}, 0.6, "stale: stamp is 0.600 s old"),
        ({}, -0.2, "invalid: stamp is 0.200 s in the future"),
        ({"position_mm": (0.0, 40.0, 0.0)}, 0.0, "implausible"),
        ({"yaw_deg": 3.0}, 0.0, "implausible"),
    ],
)
def test_rejections_carry_a_reason(plan, cfg, change, now_offset, reason):
    m = seen(plan, true_nacelle(cfg), 500)
    fields = {**m.__dict__, **change}
    if "position_mm" in change:
        fields["position_mm"] = tuple(np.add(m.position_mm, change["position_mm"]))
    m = Measurement(**fields)
    d = evaluate(m, plan, START, m.stamp + now_offset, cfg)
    assert not d.accepted and d.correction is None
    assert d.reason.startswith(reason), d.reason


def test_measurement_before_the_plan_and_during_a_blend(plan, cfg):
    N_true = true_nacelle(cfg)
    m = seen(plan, N_true, 100)
    later_start = m.stamp + 0.01  # a replan began after the image was taken
    d = evaluate(m, plan, later_start, m.stamp + 0.05, cfg)
    assert d.reason.startswith("stale: stamp is") and "before the current plan" in d.reason
    new = replan(plan, 100, evaluate(m, plan, START, m.stamp, cfg).correction)
    start2 = START + plan.t[100]
    m2 = seen(new, N_true, new.settled_index // 2, start2)
    d2 = evaluate(m2, new, start2, m2.stamp, cfg)
    assert d2.reason.startswith("busy: the previous correction blends in")


def test_a_measurement_that_disagrees_with_the_ones_before_is_not_applied(plan, cfg):
    """The nacelle does not move: good images imply the same N_true, a wrong detection does not."""
    pair = cfg.model_copy(update={"correction": cfg.correction.model_copy(update={"agree_count": 2})})
    N_true = true_nacelle(cfg)

    def decide(m, k, previous=()):
        return evaluate(m, plan, START, START + plan.t[k], pair, list(previous))

    first = decide(seen(plan, N_true, 400), 400)
    assert not first.accepted and first.reason.startswith("inconsistent: 0 earlier measurement(s)")
    assert first.nacelle is not None
    # the same nacelle seen later along the path: consistent, and N_true is recovered
    again = decide(seen(plan, N_true, 420), 420, [first.nacelle])
    assert again.accepted, again.reason
    assert np.allclose(again.nacelle, first.nacelle, atol=1e-6)
    # a detection 0.3 deg off in yaw, within max_jump_deg: refused, and it does not poison the next
    bad = decide(seen(plan, true_nacelle(cfg, yaw=0.6), 440), 440, [again.nacelle])
    assert not bad.accepted and bad.correction is None
    assert bad.reason.startswith("inconsistent: ") and "agree_deg = 0.1" in bad.reason, bad.reason
    after = decide(seen(plan, N_true, 460), 460, [bad.nacelle])
    assert after.reason.startswith("inconsistent: ")  # checked against the outlier just before it
    assert decide(seen(plan, N_true, 480), 480, [after.nacelle]).accepted
    # agree_count 3: the outlier two measurements back still blocks
    three = pair.model_copy(update={"correction": pair.correction.model_copy(update={"agree_count": 3})})
    d = evaluate(
        seen(plan, N_true, 480), plan, START, START + plan.t[480], three, [bad.nacelle, after.nacelle]
    )
    assert d.reason.startswith("inconsistent: ") and "2 before" in d.reason, d.reason


def test_step_and_total_bounds_clip_the_correction(plan, cfg):
    tight = cfg.model_copy(update={"correction": cfg.correction.model_copy(
        update={"max_step_mm": 1.0, "max_step_deg": 0.1, "max_total_mm": 1.5})})  # fmt: skip
    N_true = true_nacelle(cfg)
    k = 500
    m = seen(plan, N_true, k)
    d = evaluate(m, plan, START, m.stamp, tight)
    assert d.accepted and "clipped" in d.reason
    centre = plan.pose[k, :3].copy()
    mm, deg = step_size(d.correction, centre)
    assert mm <= 1.0 + 1e-9 and deg <= 0.1 + 1e-9
    # after that correction, the total bound leaves only 0.5 mm
    new = replan(plan, k, d.correction)
    start2 = START + plan.t[k]
    k2 = new.settled_index + 10
    m2 = seen(new, N_true, k2, start2)
    d2 = evaluate(m2, new, start2, m2.stamp, tight)
    assert d2.accepted and "max_total" in d2.reason
    origin = (np.linalg.inv(new.correction) @ np.append(new.pose[k2, :3], 1.0))[:3]
    assert step_size(d2.correction @ new.correction, origin)[0] <= 1.5 + 1e-6
    # and once the total is used up, corrections are refused
    third = replan(new, k2, d2.correction)
    start3 = start2 + new.t[k2]
    m3 = seen(third, N_true, third.settled_index + 10, start3)
    d3 = evaluate(m3, third, start3, m3.stamp, tight)
    assert not d3.accepted and d3.reason.startswith("exhausted"), d3.reason


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(-0.02, 0.02), min_size=3, max_size=3),
    st.lists(st.floats(-10, 10), min_size=3, max_size=3),
    st.floats(0.0, 1.0),
)
def test_scaled_transform_is_a_screw_fraction(rotvec, shift, f):
    T = homogeneous(Rotation.from_rotvec(rotvec), shift)
    p = np.array([2500.0, 30.0, 1100.0])
    S = scaled(T, p, f)
    full_mm, full_deg = step_size(T, p)
    mm, deg = step_size(S, p)
    assert mm == pytest.approx(f * full_mm, abs=1e-9) and deg == pytest.approx(f * full_deg, abs=1e-9)
    assert np.allclose(scaled(T, p, 1.0), T, atol=1e-9)
    assert np.allclose(scaled(T, p, 0.0), np.eye(4), atol=1e-12)


@pytest.mark.parametrize(
    "msg, message",
    [
        ({"position_mm": [0, 0, 0], "rpy_deg": [None, 0, 0]}, "missing key 'stamp'"),
        ({"stamp": 1.0, "position_mm": [0, 0], "rpy_deg": [None, 0, 0]}, "3 values"),
        ({"stamp": 1.0, "position_mm": [0, 0, 0], "rpy_deg": [None, None, 0]}, "vision pose message"),
    ],
)
def test_malformed_messages_are_one_line_value_errors(msg, message):
    with pytest.raises(ValueError, match=message):
        Measurement.from_message(msg)
