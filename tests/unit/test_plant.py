"""The simulated cell's ground truth: the camera's view through the true nacelle frame."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from cellgate.demo.plant import CalibrationError, CellPlant
from gateway.trajectory import plan_path
from gateway.trajectory.path import load_path

NONE = CalibrationError(0.0, 0.0, (0.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def plan(cfg):
    return plan_path(cfg)


def test_without_error_the_camera_sees_the_planned_path(cfg, plan):
    plant = CellPlant(cfg, NONE)
    path_B = load_path(cfg)
    for q, goal in ((plan.q[0], path_B[0]), (plan.q[-1], path_B[-1])):
        pose_B = plant.target_in_B(q)
        np.testing.assert_allclose(pose_B[[0, 2]], goal[:2], atol=1e-6)
        assert pose_B[1] == pytest.approx(0.0, abs=1e-6)
        assert pose_B[4] == pytest.approx(goal[2], abs=1e-6)  # pitch about Y_B is the path's alpha
        assert plant.error_to(q, goal) == pytest.approx((0.0, 0.0), abs=1e-6)


def test_the_brief_error_moves_the_path_end_by_centimetres(cfg, plan):
    """0.3 deg yaw alone moves the end of the 3 m path by ~16 mm: what the correction must remove."""
    distance, angle = CellPlant(cfg, CalibrationError(0.3, 0.0, (0.0, 0.0, 0.0))).error_to(
        plan.q[-1], load_path(cfg)[-1]
    )
    assert distance == pytest.approx(3000 * np.radians(0.3), rel=0.05)
    assert angle == pytest.approx(0.3, abs=1e-6)


@settings(max_examples=40, deadline=None)
@given(
    yaw=st.floats(-1, 1), pitch=st.floats(-1, 1),
    offset=st.tuples(*[st.floats(-10, 10)] * 3),
)  # fmt: skip
def test_error_is_the_true_frame_in_the_calibrated_one(cfg, plan, yaw, pitch, offset):
    """The plant's view of the planned end equals E^-1 applied to the planned end pose in B."""
    err = CalibrationError(yaw, pitch, offset)
    E = err.transform()
    pose_B = CellPlant(cfg, err).target_in_B(plan.q[-1])
    goal = load_path(cfg)[-1]
    G = np.eye(4)
    G[:3, :3] = Rotation.from_euler("y", goal[2], degrees=True).as_matrix()
    G[:3, 3] = [goal[0], 0.0, goal[1]]
    seen = np.linalg.inv(E) @ G
    np.testing.assert_allclose(pose_B[:3], seen[:3, 3], atol=1e-6)
    R = Rotation.from_euler("xyz", pose_B[3:], degrees=True).as_matrix()
    np.testing.assert_allclose(R, seen[:3, :3], atol=1e-9)
