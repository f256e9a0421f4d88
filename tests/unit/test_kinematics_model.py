"""The platform kinematics pinned to the paper's equations and the brief's conventions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from gateway.config import AXIS_NAMES
from gateway.kinematics import AxisLimitError, KinematicsError, PosePlatform, ScissorLift, WorkspaceError

# Hand-computed with L = 700, B0 = 1000 (2L = 1400):
#   sqrt(1400^2 - 1000^2) = sqrt(960000)  = 979.7958971132712
#   slider at 400 mm: sqrt(1400^2 - 600^2) = sqrt(1600000) = 1264.9110640673518
H0 = 979.7958971132712
Z_AT_400 = 1264.9110640673518 - H0  # 285.1151669540806 mm


@pytest.fixture(scope="module")
def platform(cfg) -> PosePlatform:
    return PosePlatform.from_config(cfg)


def test_lift_matches_eqs_1_and_4():
    lift = ScissorLift(700.0, 1000.0, 1600.0)
    assert lift.h0 == pytest.approx(H0, abs=1e-12)
    assert float(lift.height(400.0)) == pytest.approx(Z_AT_400, abs=1e-9)
    assert float(lift.height(0.0)) == pytest.approx(0.0, abs=1e-12)  # z = 0 with the slider home
    assert float(lift.slider(Z_AT_400)) == pytest.approx(400.0, abs=1e-9)
    assert lift.z_max == pytest.approx(1400.0 - H0)


def test_lift_is_nonlinear_in_the_slider():
    """Equal slider increments do not give equal lifts: Z and B are never commanded incrementally."""
    lift = ScissorLift(700.0, 1000.0, 1600.0)
    z = lift.height(np.array([0.0, 100.0, 200.0, 300.0]))
    steps = np.diff(z)
    assert steps[0] > steps[2] * 1.2  # lift per mm of slider falls as the slider travels in


def test_pitch_sign_follows_eq_3_rear_up_lowers_the_front(platform):
    """Raising the rear support A1 (slider B1) gives positive theta, which lowers the front (+X_A)."""
    q = np.array([0.0, 0.0, 400.0, 0.0, 0.0])  # B1 (rear) lifted to Z_AT_400, B2 (front) home
    pose = platform.forward(q)
    theta = math.atan(Z_AT_400 / 1600.0)
    assert pose[3] == pytest.approx(math.degrees(theta), abs=1e-12)
    assert pose[3] > 0
    # T = Trans(0, 0, z) * RotY(theta) * Trans(t) with t = (1500, 0, 900) and z the mean lift.
    tx, _, tz = platform.t
    expected = [
        math.cos(theta) * tx + math.sin(theta) * tz,
        0.0,
        Z_AT_400 / 2 - math.sin(theta) * tx + math.cos(theta) * tz,
    ]
    np.testing.assert_allclose(pose[:3], expected, atol=1e-9)
    level = platform.forward(np.array([0.0, 0.0, 200.0, 200.0, 0.0]))
    assert pose[2] < level[2] + Z_AT_400  # the front-mounted target went down relative to a level lift


def test_front_support_is_b2(platform):
    """Lifting only the front slider B2 gives negative pitch (front up)."""
    assert platform.forward(np.array([0.0, 0.0, 0.0, 400.0, 0.0]))[3] < 0


def test_yaw_is_about_the_tilted_platform_normal(platform):
    """RotY(theta) * RotZ(psi): the engine axis d = (cos t cos p, sin p, -sin t cos p)."""
    pose = np.array([2000.0, 0.0, 1100.0, 3.0, 4.0])
    d = PosePlatform.rotation(pose).apply([1.0, 0.0, 0.0])
    t, p = np.radians(3.0), np.radians(4.0)
    np.testing.assert_allclose(d, [np.cos(t) * np.cos(p), np.sin(p), -np.sin(t) * np.cos(p)], atol=1e-15)


def test_home_pose_is_the_tool_offset(platform):
    np.testing.assert_allclose(
        platform.forward(np.zeros(5)), [*platform.t[:2], platform.t[2], 0.0, 0.0], atol=1e-12
    )


@settings(max_examples=200, deadline=None)
@given(
    pitch=st.floats(-60, 60),
    yaw=st.floats(-80, 80),
    roll=st.floats(-30, 30),
)
def test_orientation_matching_recovers_pitch_yaw_and_reports_roll(pitch, yaw, roll):
    rot = Rotation.from_euler("YZX", [pitch, yaw, roll], degrees=True)  # intrinsic: RotY * RotZ * RotX
    p, y, r = PosePlatform.pitch_yaw_from_rotation(rot)
    assert float(p) == pytest.approx(pitch, abs=1e-9)
    assert float(y) == pytest.approx(yaw, abs=1e-9)
    assert float(r) == pytest.approx(roll, abs=1e-9)


def test_orientation_matching_is_vectorized():
    angles = np.array([[1.0, 2.0, 0.5], [-3.0, 0.5, -1.0]])
    p, y, r = PosePlatform.pitch_yaw_from_rotation(Rotation.from_euler("YZX", angles, degrees=True))
    np.testing.assert_allclose(np.stack([p, y, r], axis=-1), angles, atol=1e-9)


# -- error paths --------------------------------------------------------------------------------------


def test_above_the_scissors_reach_is_a_workspace_error(platform):
    with pytest.raises(WorkspaceError, match=r"^B1: support lift .* outside the scissor's reach") as err:
        platform.inverse(np.array([1600.0, 0.0, 2000.0, 0.0, 0.0]))
    assert err.value.axis == "B1"


def test_front_slider_domain_names_b2(platform):
    # A steep negative pitch lifts the front support beyond its reach while the rear stays inside.
    with pytest.raises(WorkspaceError) as err:
        platform.inverse(np.array([1500.0, 0.0, 1600.0, -20.0, 0.0]))
    assert err.value.axis == "B2"


def test_beyond_slider_limit_names_axis_value_and_limit(platform):
    # 380 mm lift on both supports needs ~ 800 mm of slider travel: reachable, beyond max 600.
    pose = platform.forward(np.zeros(5)) + np.array([0.0, 0.0, 380.0, 0.0, 0.0])
    with pytest.raises(
        AxisLimitError, match=r"^B1 = \d+\.\d+ mm is beyond its max limit 600\.0000 mm$"
    ) as err:
        platform.inverse(pose)
    assert (err.value.axis, err.value.side, err.value.limit) == ("B1", "max", 600.0)


@pytest.mark.parametrize("side", ["min", "max"])
@pytest.mark.parametrize("axis", AXIS_NAMES)
def test_every_axis_limit_is_checked_after_ik(platform, cfg, axis, side):
    """A pose reachable by the mechanism but needing one axis past its travel names that axis."""
    k = AXIS_NAMES.index(axis)
    q = np.array([100.0, 0.0, 100.0, 100.0, 0.0])
    q[k] = cfg.axes[axis].min - 5.0 if side == "min" else cfg.axes[axis].max + 5.0
    with pytest.raises(AxisLimitError) as err:
        platform.inverse(platform.forward(q))
    assert (err.value.axis, err.value.side) == (axis, side)
    assert f"{axis} = " in str(err.value) and f"{side} limit" in str(err.value)


def test_vectorized_errors_name_the_point_index(platform):
    q = np.tile([100.0, 0.0, 100.0, 100.0, 0.0], (5, 1))
    poses = platform.forward(q)
    poses[3, 1] += 500.0  # Y beyond its limit at point 3
    with pytest.raises(AxisLimitError, match=r"\(point 3\)$") as err:
        platform.inverse(poses)
    assert (err.value.axis, err.value.index) == ("Y", 3)
    poses[3, 1] -= 500.0
    poses[2, 2] += 1000.0
    with pytest.raises(WorkspaceError, match=r"\(point 2\)$"):
        platform.inverse(poses)


def test_nan_and_bad_shape_never_pass(platform):
    with pytest.raises(KinematicsError, match="NaN"):
        platform.inverse(np.array([1.0, 2.0, np.nan, 0.0, 0.0]))
    with pytest.raises(KinematicsError, match="5 components"):
        platform.inverse(np.zeros(4))
    with pytest.raises(KinematicsError, match="NaN"):
        platform.joints.to_counts(np.array([0.0, np.inf, 0, 0, 0]))


def test_pitch_beyond_model(platform):
    with pytest.raises(WorkspaceError, match=r"pitch 95\.0000 deg"):
        platform.inverse(np.array([1500.0, 0.0, 1000.0, 95.0, 0.0]))


def test_forward_beyond_long_link(platform):
    with pytest.raises(WorkspaceError, match=r"^B2 = 2500\.0000 mm"):
        platform.forward(np.array([0.0, 0.0, 0.0, 2500.0, 0.0]))


def test_forward_can_check_limits(platform):
    with pytest.raises(AxisLimitError, match=r"^B2"):
        platform.forward(np.array([0.0, 0.0, 0.0, 700.0, 0.0]), check_limits=True)


def test_axis_order_is_the_contract():
    assert AXIS_NAMES == ("X", "Y", "B1", "B2", "C")
