"""The correction math: from vision poses through the nacelle estimate to a bounded step nT, and
the replans that blend it in (superseding one another) with continuous position, velocity and
acceleration. No cell: plans and the true nacelle only."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from gateway.correction import (
    Measurement,
    insignificance,
    next_correction,
    observation,
    refusal,
    scaled,
    step_size,
    target_correction,
)
from gateway.estimator import NacelleEstimator, Observation, error_transform, predict
from gateway.trajectory import plan_path, replan
from gateway.trajectory.check import differences
from gateway.trajectory.path import homogeneous, nacelle_transform, pose_transforms


@pytest.fixture(scope="module")
def plan(cfg):
    return plan_path(cfg)


def error_of(yaw=0.3, pitch=0.2, shift=(0.0, 3.0, -2.0)) -> np.ndarray:
    """A calibration error E in B: the true nacelle frame is A_T_B E."""
    return homogeneous(Rotation.from_euler("ZY", [yaw, pitch], degrees=True), shift)


def seen(N_true, A_p, stamp: float, rng=None, sigma=(0.02, 0.02, 0.05, 0.005, 0.005)) -> Measurement:
    """What the camera reports for the target at A_p: its pose in the true nacelle frame."""
    B = np.linalg.inv(N_true) @ A_p
    d = B[:3, 0]
    z = np.array([*B[:3, 3], math.degrees(-math.asin(d[2])), math.degrees(math.atan2(d[1], d[0]))])
    if rng is not None:
        z = z + rng.normal(size=5) * sigma
    msg = {"stamp": stamp, "position_mm": z[:3].tolist(), "rpy_deg": [None, z[3], z[4]], "valid": True}
    msg["sigma"] = {"position_mm": list(sigma[:3]), "rpy_deg": [None, *sigma[3:]]}
    return Measurement.from_message(msg)


def end_error(plan, N_true) -> tuple[float, float]:
    """(mm, deg) of the plan's last target from the path's end on the true nacelle."""
    end = np.linalg.inv(N_true) @ pose_transforms(plan.pose[-1])
    return float(np.linalg.norm(end[:3, 3] - [3000.0, 0.0, 0.0])), math.degrees(
        math.acos(min(1.0, end[0, 0]))
    )


def test_the_estimate_of_exact_poses_carries_the_path_onto_the_true_nacelle(plan, cfg):
    E = error_of()
    N_true = nacelle_transform(cfg) @ E
    est = NacelleEstimator.for_config(nacelle_transform(cfg), cfg.correction)
    for k in range(0, len(plan), len(plan) // 20):
        A_p = pose_transforms(plan.pose[k])
        assert est.add(observation(seen(N_true, A_p, 0.0), A_p, cfg)) is None
    assert np.allclose(est.transform(), E, atol=1e-6)
    nT, why = next_correction(target_correction(est.transform(), cfg), plan, 100, cfg)
    assert why.startswith("accepted")
    mm, deg = end_error(replan(plan, 100, nT), N_true)
    assert mm < 1e-3 and deg < 1e-5


def test_no_step_while_the_estimate_agrees_with_the_plan(plan, cfg):
    """With no calibration error and an estimate that has not moved, the loop does not hunt."""
    nT, why = next_correction(target_correction(np.eye(4), cfg), plan, 100, cfg)
    assert nT is None and why.startswith("below threshold")


def test_an_estimate_of_noise_alone_never_steers(plan, cfg):
    """No calibration error, noisy poses: the estimate wanders within its sigma and no step goes
    out (it would pass the size threshold: at 4 m the noise moves the path's end by tenths of a mm)."""
    rng = np.random.default_rng(5)
    A_T_B = nacelle_transform(cfg)
    est = NacelleEstimator.for_config(A_T_B, cfg.correction)
    sigma = np.array([0.2, 0.05, 0.05, 0.1, 0.1])
    steered = 0
    for k in range(0, len(plan), len(plan) // 100):
        A_p = pose_transforms(plan.pose[k])
        z = predict(np.zeros(5), np.linalg.inv(A_T_B) @ A_p[None])[0] + rng.normal(size=5) * sigma
        est.add(Observation(float(k), A_p, z, sigma))
        if est.trusted and insignificance(est.x, est.sigma, np.eye(4), cfg) is None:
            steered += 1
    assert steered == 0
    # a real error is news at once
    x = np.array([0.0, 2.0, 2.0, 0.2, 0.3])
    assert insignificance(x, est.sigma, np.eye(4), cfg) is None
    applied = target_correction(error_transform(x), cfg)
    assert insignificance(x, est.sigma, applied, cfg).startswith("not significant")


@pytest.mark.parametrize(
    "change, now_offset, reason",
    [
        ({"valid": False}, 0.1, "invalid"),
        ({"position_mm": [math.nan, 0.0, 0.0]}, 0.1, "invalid"),
        ({}, 5.0, "stale"),
        ({}, -1.0, "invalid: stamp is"),
    ],
)
def test_refusals_carry_a_reason(cfg, change, now_offset, reason):
    msg = {
        "stamp": 100.0,
        "position_mm": [0.0, 0.0, 0.0],
        "rpy_deg": [None, 0.0, 0.0],
        "valid": True,
        **change,
    }
    assert refusal(Measurement.from_message(msg), 100.0 + now_offset, cfg).startswith(reason)


def test_steps_are_bounded_per_step_and_in_total(plan, cfg):
    tight = cfg.model_copy(
        update={"correction": cfg.correction.model_copy(update={"max_step_mm": 0.5, "max_total_mm": 1.0})}
    )
    C = target_correction(error_of(0.0, 0.0, (0.0, 3.0, 0.0)), cfg)
    nT, why = next_correction(C, plan, 100, tight)
    assert "clipped" in why
    centre = pose_transforms(plan.pose[100])[:3, 3]
    assert step_size(nT, centre)[0] == pytest.approx(0.5, abs=1e-6)
    second = replan(plan, 100, nT)
    nT2, _ = next_correction(C, second, 200, tight)
    third = replan(second, 200, nT2)
    total_mm, _ = step_size(third.correction, centre)
    assert total_mm <= 1.0 + 1e-6
    nT3, why3 = next_correction(C, third, 300, tight)
    assert nT3 is None and why3.startswith("exhausted")


def test_a_superseding_correction_keeps_position_velocity_and_acceleration_continuous(plan, cfg):
    """A second correction that starts while the first still blends in: the stream stays smooth and
    within every axis limit across both switches."""
    first = replan(plan, 200, target_correction(error_of(0.2, 0.1, (0.0, 2.0, 1.0)), cfg))
    mid = first.settled_index // 2
    assert mid > 10
    C2 = target_correction(error_of(0.35, 0.25, (0.0, 3.0, -1.0)), cfg)
    nT2, _ = next_correction(C2, first, mid, cfg)
    second = replan(first, mid, nT2)
    stream = np.concatenate([plan.q[:200], first.q[:mid], second.q])
    dt = plan.dt
    v, a, _j = differences(stream, dt, np.repeat(stream[:1], 3, axis=0), held=False)
    limits = plan.full_limits.rates
    assert (np.abs(v).max(axis=0) <= limits[0] * (1 + 1e-6)).all()
    assert (np.abs(a).max(axis=0) <= limits[1] * (1 + 1e-6)).all()
    for switch in (200, 200 + mid):  # no jump in velocity or acceleration at either switch
        window = slice(switch - 3, switch + 3)
        assert np.abs(np.diff(v[window], axis=0)).max() < 2 * limits[1].max() * dt
        assert np.abs(np.diff(a[window], axis=0)).max() < 2 * limits[2].max() * dt
    N_true = nacelle_transform(cfg) @ error_of(0.35, 0.25, (0.0, 3.0, -1.0))
    mm, deg = end_error(second, N_true)
    assert mm < 1e-3 and deg < 1e-5


def test_closed_loop_on_noisy_poses_lands_on_the_true_axis(plan, cfg):
    """Noisy delayed poses at 10 Hz along the path, fused and steered as the daemon does."""
    rng = np.random.default_rng(7)
    N_true = nacelle_transform(cfg) @ error_of()
    est = NacelleEstimator.for_config(nacelle_transform(cfg), cfg.correction)
    start, k, applied = 0.0, 0, 0
    while k + 50 < len(plan):
        k += 50
        A_p = pose_transforms(plan.pose[k])
        est.add(observation(seen(N_true, A_p, start + plan.t[k], rng), A_p, cfg))
        if not est.trusted:
            continue
        switch = min(k + 40, len(plan) - 1)  # the result arrives 50 ms late, switch 30 ms later
        nT, _ = next_correction(target_correction(est.transform(), cfg), plan, switch, cfg)
        if nT is not None:
            start += plan.t[switch]
            plan, k = replan(plan, switch, nT), switch - switch
            applied += 1
    mm, deg = end_error(plan, N_true)
    assert applied >= 3
    assert mm < 0.05 and deg < 0.005, (mm, deg, applied)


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
