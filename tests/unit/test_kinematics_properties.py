"""Property-based round trips over the whole workspace (every axis anywhere within its limits)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from gateway.config import AXIS_NAMES, load_config
from gateway.kinematics import PosePlatform

CFG = load_config()
PLATFORM = PosePlatform.from_config(CFG)
LOW = np.array([CFG.axes[n].min for n in AXIS_NAMES])
HIGH = np.array([CFG.axes[n].max for n in AXIS_NAMES])

unit = st.floats(0.0, 1.0, allow_nan=False)
axis_vectors = st.tuples(*[unit] * 5).map(lambda u: LOW + np.array(u) * (HIGH - LOW))


@settings(max_examples=500, deadline=None)
@given(axis_vectors)
def test_fk_ik_round_trip_to_1e9(q):
    pose = PLATFORM.forward(q)
    q2 = PLATFORM.inverse(pose)
    np.testing.assert_allclose(q2, q, rtol=0, atol=1e-9)
    pose2 = PLATFORM.forward(q2)
    np.testing.assert_allclose(pose2[:3], pose[:3], rtol=0, atol=1e-9)  # mm
    np.testing.assert_allclose(pose2[3:], pose[3:], rtol=0, atol=1e-9)  # degrees


@settings(max_examples=100, deadline=None)
@given(st.lists(axis_vectors, min_size=1, max_size=40))
def test_vectorized_equals_single_pose(qs):
    q = np.array(qs)
    poses = PLATFORM.forward(q)
    for i in range(len(q)):
        np.testing.assert_allclose(poses[i], PLATFORM.forward(q[i]), rtol=0, atol=1e-12)
    back = PLATFORM.inverse(poses)
    for i in range(len(q)):
        np.testing.assert_allclose(back[i], PLATFORM.inverse(poses[i]), rtol=0, atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(axis_vectors)
def test_counts_round_trip_within_one_count(q):
    pose = PLATFORM.forward(q)
    counts = PLATFORM.inverse_counts(pose)
    assert counts.dtype == np.int64
    exact = q * PLATFORM.joints.counts_per_unit
    assert np.all(np.abs(counts - exact) <= 0.5 + 1e-6)
    back = PLATFORM.joints.from_counts(counts)
    assert np.all(np.abs(PLATFORM.joints.to_counts(back) - counts) == 0)
    # FK of the quantized axes is within one count of each axis away from the pose.
    assert np.all(np.abs(PLATFORM.inverse(PLATFORM.forward_counts(counts), check_limits=False) - back) < 1e-9)


@settings(max_examples=100, deadline=None)
@given(axis_vectors)
def test_jacobian_matches_finite_differences(q):
    pose = PLATFORM.forward(q)
    jac = PLATFORM.jacobian(pose)
    h = 1e-4
    for j in range(5):
        e = np.zeros(5)
        e[j] = h
        num = (
            PLATFORM.inverse(pose + e, check_limits=False) - PLATFORM.inverse(pose - e, check_limits=False)
        ) / (2 * h)
        np.testing.assert_allclose(jac[:, j], num, rtol=1e-5, atol=1e-6)


def test_jacobian_vectorized_and_condition_grows_toward_full_lift():
    q = np.array([[0, 0, 0, 0, 0], [0, 0, 300, 300, 0], [0, 0, 600, 600, 0]], dtype=float)
    poses = PLATFORM.forward(q)
    jac = PLATFORM.jacobian(poses)
    assert jac.shape == (3, 5, 5)
    np.testing.assert_allclose(jac[1], PLATFORM.jacobian(poses[1]))
    cond = PLATFORM.condition(poses)
    # Lift authority dz/dx falls as the sliders travel toward the pivot: dx/dz grows, so does cond.
    assert cond[0] < cond[1] < cond[2]


@settings(max_examples=50, deadline=None)
@given(arrays(np.float64, (3, 5), elements=st.floats(-1e4, 1e4)))
def test_inverse_never_returns_nan(poses):
    """Any finite input either gives finite axes or raises: never a NaN."""
    try:
        q = PLATFORM.inverse(poses, check_limits=False)
    except ValueError:
        return
    assert np.isfinite(q).all()


@pytest.mark.parametrize("n", [1, 7])
def test_shapes(n):
    q = np.zeros((n, 5))
    assert PLATFORM.forward(q).shape == (n, 5)
    assert PLATFORM.forward(np.zeros(5)).shape == (5,)
