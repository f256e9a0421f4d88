"""The nacelle estimator on synthetic poses of known covariance: convergence, consistency, outliers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.config import load_config
from gateway.estimator import NacelleEstimator, Observation, error_params, error_transform, predict
from gateway.trajectory import plan_path
from gateway.trajectory.path import nacelle_transform, pose_transforms

SIGMA = np.array([0.02, 0.02, 0.08, 0.01, 0.01])


@pytest.fixture(scope="module")
def setting():
    cfg = load_config()
    plan = plan_path(cfg)
    A_p = pose_transforms(plan.pose[:: max(1, len(plan) // 60)])
    return cfg, nacelle_transform(cfg), A_p


def observe(A_T_B, A_p, x_true, rng, sigma=SIGMA):
    """Noisy observations of the target poses A_p for a true calibration error x_true."""
    z = predict(np.asarray(x_true, float), np.linalg.inv(A_T_B) @ A_p)
    z = z + rng.normal(size=z.shape) * sigma
    return [Observation(float(k), T, zk, sigma) for k, (T, zk) in enumerate(zip(A_p, z))]


def true_error(rng) -> np.ndarray:
    """Within the closed-loop bench's ranges: offset +-5 mm, pitch +-0.3 deg, yaw +-0.5 deg."""
    return np.concatenate([rng.uniform(-5, 5, 3), [rng.uniform(-0.3, 0.3), rng.uniform(-0.5, 0.5)]])


def test_estimate_converges_and_its_normalized_error_is_consistent(setting):
    cfg, A_T_B, A_p = setting
    rng = np.random.default_rng(3)
    nees, refused, total = [], 0, 0
    for _ in range(20):
        x_true = true_error(rng)
        est = NacelleEstimator.for_config(A_T_B, cfg.correction)
        for obs in observe(A_T_B, A_p, x_true, rng):
            refused += est.add(obs) is not None
            total += 1
        err = est.x - x_true
        nees.append(float(err @ np.linalg.solve(est.P, err)))
        assert np.all(np.abs(err) < 5 * est.sigma), (err, est.sigma)
    # the outlier test refuses a good pose with probability outlier_p (0.001)
    assert refused <= 0.005 * total
    # chi-square with 5 dof: mean 5; over 20 trials the mean lies in [3.1, 7.3] with 99% probability
    assert 3.1 < np.mean(nees) < 7.3, np.mean(nees)


def test_outliers_are_refused_and_do_not_move_the_estimate(setting):
    cfg, A_T_B, A_p = setting
    rng = np.random.default_rng(5)
    x_true = np.array([1.0, -2.0, 3.0, 0.2, -0.3])
    clean = NacelleEstimator.for_config(A_T_B, cfg.correction)
    dirty = NacelleEstimator.for_config(A_T_B, cfg.correction)
    refused = 0
    for k, obs in enumerate(observe(A_T_B, A_p, x_true, rng)):
        clean.add(obs)
        if k % 7 == 3:  # a wrong detection: 0.5 deg off in yaw, claiming the usual sigma
            bad = Observation(obs.stamp, obs.A_p, obs.z + np.array([0, 0, 0, 0, 0.5]), obs.sigma)
            refused += dirty.add(bad) is not None
        dirty.add(obs)
    assert refused >= 7
    assert np.all(np.abs(dirty.x - clean.x) < 0.5 * clean.sigma + 1e-9), (dirty.x, clean.x)


def test_a_wrong_first_pose_does_not_capture_the_estimate(setting):
    cfg, A_T_B, A_p = setting
    rng = np.random.default_rng(9)
    x_true = np.array([0.0, 2.0, -1.0, -0.1, 0.25])
    obs = observe(A_T_B, A_p, x_true, rng)
    est = NacelleEstimator.for_config(A_T_B, cfg.correction)
    first = Observation(0.0, obs[0].A_p, obs[0].z + np.array([3.0, 0, 0, 0.8, -0.6]), obs[0].sigma)
    est.add(first)
    for o in obs[1:]:
        est.add(o)
    assert first not in est.observations
    assert np.all(np.abs(est.x - x_true) < 5 * est.sigma)


def test_invalid_observations_are_refused_with_a_reason(setting):
    cfg, A_T_B, A_p = setting
    est = NacelleEstimator.for_config(A_T_B, cfg.correction)
    for z, sigma in ((np.array([np.nan, 0, 0, 0, 0]), SIGMA), (np.zeros(5), np.zeros(5))):
        assert est.add(Observation(0.0, A_p[0], z, sigma)).startswith("invalid")
    assert not est.observations


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-20, 20), min_size=3, max_size=3), st.floats(-2, 2), st.floats(-2, 2))
def test_prediction_of_the_identity_error_is_the_calibrated_pose(offset, pitch, yaw):
    """x = 0 predicts the pose as the calibrated frame B sees it; x moves it as E^-1 does."""
    cfg = load_config()
    A_T_B = nacelle_transform(cfg)
    A_p = pose_transforms(np.array([[1600.0, 20.0, 1100.0, 0.5, -1.0]]))
    B = np.linalg.inv(A_T_B) @ A_p
    assert np.allclose(predict(np.zeros(5), B)[0, :3], B[0, :3, 3])
    x = np.array([*offset, pitch, yaw])
    moved = np.linalg.inv(error_transform(x)) @ B
    assert np.allclose(predict(x, B)[0, :3], moved[0, :3, 3])


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-50, 50), min_size=3, max_size=3), st.floats(-5, 5), st.floats(-170, 170))
def test_error_params_inverts_error_transform(offset, pitch, yaw):
    x = np.array([*offset, pitch, yaw])
    assert np.allclose(error_params(error_transform(x)), x, atol=1e-9)
