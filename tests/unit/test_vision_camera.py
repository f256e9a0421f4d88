"""Camera model and frame conventions (BRIEF section 5)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from vision.camera import (
    R_CB,
    Camera,
    axis_angle_deg,
    plane_from_centre_normal,
    plane_to_pose_B,
    pose_to_plane,
    rotation_from_rpy,
)


def test_axes_follow_the_brief(cfg):
    cam = Camera.from_config(cfg)
    # x_cam = +Y_B, y_cam = -Z_B, z_cam = -X_B
    assert np.allclose(R_CB @ [0, 1, 0], [1, 0, 0])
    assert np.allclose(R_CB @ [0, 0, 1], [0, -1, 0])
    assert np.allclose(R_CB @ [1, 0, 0], [0, 0, -1])
    # A target on the nacelle axis, facing the camera, is imaged at the principal point, 4000 - x away.
    plane = pose_to_plane(np.array([1000.0, 0, 0]), np.eye(3), cam)
    assert np.allclose(plane.X0, [0, 0, cam.distance_mm - 1000.0])
    assert np.allclose(plane.n, [0, 0, -1])  # faces the camera
    assert np.allclose(cam.project(plane.X0), [cam.cx, cam.cy])
    # +Y_B appears to the right (+u), +Z_B up (-v).
    assert cam.project(plane.X0 + R_CB @ [0, 10, 0])[0] > cam.cx
    assert cam.project(plane.X0 + R_CB @ [0, 0, 10])[1] < cam.cy


def test_rpy_matches_scipy():
    R = rotation_from_rpy(10, -3, 7)
    assert np.allclose(R, Rotation.from_euler("xyz", [10, -3, 7], degrees=True).as_matrix())


@settings(max_examples=60, deadline=None)
@given(
    x=st.floats(0, 3500),
    y=st.floats(-50, 50),
    z=st.floats(-50, 50),
    roll=st.floats(-180, 180),
    pitch=st.floats(-20, 20),
    yaw=st.floats(-20, 20),
)
def test_pose_round_trip_drops_only_roll(cfg, x, y, z, roll, pitch, yaw):
    cam = Camera.from_config(cfg)
    plane = pose_to_plane(np.array([x, y, z]), rotation_from_rpy(roll, pitch, yaw), cam)
    # What a measurement can rebuild: centre and normal, roll set to zero.
    rebuilt = plane_from_centre_normal(plane.X0, plane.n)
    position, p, w = plane_to_pose_B(rebuilt, cam)
    assert np.allclose(position, [x, y, z], atol=1e-9)
    assert abs(p - pitch) < 1e-9 and abs(w - yaw) < 1e-9
    assert axis_angle_deg(rebuilt.n, plane.n) < 1e-6


def test_distortion_round_trip():
    cam = Camera(2800, 2800, 1023.5, 767.5, 2048, 1536, 4000, (-0.1, 0.05, 1e-4, -2e-4, 0.0))
    uv = np.array([[100.0, 200.0], [1500.0, 900.0], [1023.5, 767.5]])
    ideal = cam.undistort_pixels(uv)
    xn = (ideal - [cam.cx, cam.cy]) / [cam.fx, cam.fy]
    back = cam.project(np.column_stack([xn, np.ones(3)]))
    assert np.allclose(back, uv, atol=1e-3)
