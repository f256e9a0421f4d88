"""Normal alignment: the pitch/yaw solution, the pivot about the drilling point, the closed loop."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from gateway.align import (
    AlignError,
    SimulatedMotion,
    ToolFrame,
    align,
    aligned_pose,
    pitch_yaw_aligning,
)
from gateway.config.laser import PanelConfig
from gateway.kinematics import PosePlatform
from gateway.messaging.laser import LaserNormal
from vision.laser.normal import NormalEstimator
from vision.laser.sensors import SimulatedSensors
from vision.laser.sim import PanelLaser
from vision.laser.surfaces import Surface

# Panel local +Z (its normal) along +X of the target frame, toward the tool, then tilted a little.
FACE_X = Rotation.from_euler("y", 90.0, degrees=True)


@pytest.fixture(scope="module")
def platform(cfg):
    return PosePlatform.from_config(cfg)


@pytest.fixture(scope="module")
def start(platform):
    return platform.forward(np.array([100.0, 0.0, 300.0, 300.0, 0.0]))


def _cell(
    cfg,
    platform,
    start,
    panel_tilt=(1.0, -0.8),
    gain=1.0,
    noise_deg=0.0,
    method="plane",
    shape="plate",
    radius=None,
    seed=0,
):
    tool = ToolFrame.from_config(cfg.laser)
    # The tool 85 mm in front of the target (drilling along -X_A), a little off its centre.
    tool = ToolFrame(tool.rotation, start[:3] + np.array([85.0, 4.0, -3.0]))
    rot = FACE_X * Rotation.from_euler("xy", panel_tilt, degrees=True)
    if shape == "plate":
        panel = Surface.plate(rotation=rot, translation=[0.0, 0.0, 0.0])
        pcfg = PanelConfig()
    else:
        panel = getattr(Surface, shape)(radius, rotation=rot, translation=[0.0, 0.0, 0.0])
        pcfg = PanelConfig(shape=shape, radius_mm=radius, axis=[1.0, 0.0, 0.0])  # local X in the tool frame
    motion = SimulatedMotion(
        platform,
        start,
        gain=gain,
        noise_deg=noise_deg,
        noise_mm=0.01 if noise_deg else 0.0,
        rng=np.random.default_rng(seed),
    )
    sim = SimulatedSensors.from_config(cfg.laser, seed=seed)
    sim.noise_mm = 0.0005
    est = NormalEstimator(sim.truth, method, panel=pcfg)
    laser = PanelLaser(sim, est, panel, tool.rotation, tool.position, lambda: motion.actual_pose)
    return tool, motion, laser


def test_tool_frame_default_drills_along_minus_x(cfg):
    tool = ToolFrame.from_config(cfg.laser)
    np.testing.assert_allclose(tool.rotation.apply([0, 0, 1.0]), [-1.0, 0, 0], atol=1e-12)


def test_ideal_loop_converges_and_keeps_the_drilling_point(cfg, platform, start):
    tool, motion, laser = _cell(cfg, platform, start)
    before = tool.point_to_A(laser.surface().drill_point())
    steps = []
    result = align(motion, laser, platform, tool, report=steps.append)
    assert result.converged and result.tilt_deg <= 0.05
    assert steps[0].tilt_deg == pytest.approx(np.hypot(1.0, 0.8), abs=0.3)
    assert len(result.steps) <= 3 and steps == result.steps
    assert steps[-1].command is None and all(s.command is not None for s in steps[:-1])
    after = tool.point_to_A(laser.surface().drill_point())
    assert np.linalg.norm(after - before) < 0.01  # turned about the drilling point
    assert result.to_json()["converged"] is True


def test_loop_converges_with_motion_errors_on_a_curved_panel(cfg, platform, start):
    tool, motion, laser = _cell(
        cfg,
        platform,
        start,
        (-1.2, 1.0),
        gain=0.8,
        noise_deg=0.005,
        method="radius",
        shape="cylinder",
        radius=500.0,
        seed=3,
    )
    result = align(motion, laser, platform, tool, tolerance_deg=0.05, max_steps=10)
    assert result.converged, result.reason
    assert 2 <= len(result.steps) <= 11
    assert result.steps[-1].tilt_deg <= 0.05 < result.steps[0].tilt_deg


def test_loop_reports_failure_to_converge(cfg, platform, start):
    tool, motion, laser = _cell(cfg, platform, start, gain=0.3)
    result = align(motion, laser, platform, tool, tolerance_deg=0.01, max_steps=2)
    assert not result.converged and "after 2 moves" in result.reason and len(result.steps) == 3


def test_invalid_measurement_stops_before_moving(cfg, platform, start):
    tool, motion, _ = _cell(cfg, platform, start)

    class Bad:
        def measure(self, timeout_s):
            return LaserNormal(
                stamp=1.0,
                seq=0,
                normal=None,
                tilt_deg=None,
                residual_mm=None,
                valid=False,
                reason="sensor 2: no reading (out of range or no return)",
                method="plane",
            )

    result = align(motion, Bad(), platform, tool)
    assert not result.converged and "invalid normal: sensor 2" in result.reason and motion.moves == 0

    class Late:
        def measure(self, timeout_s):
            raise TimeoutError(f"no normal within {timeout_s} s")

    result = align(motion, Late(), platform, tool, timeout_s=0.5)
    assert not result.converged and "no normal within 0.5 s" in result.reason


def test_implausible_step_and_limits_are_refused(cfg, platform, start):
    tool = ToolFrame.from_config(cfg.laser)
    n = Rotation.from_euler("y", 30.0, degrees=True).apply([0, 0, -1.0])
    with pytest.raises(AlignError, match=r"would turn the panel by 30\.00 deg"):
        aligned_pose(start, n, [0, 0, 85.0], tool, max_step_deg=12.0)
    sideways = ToolFrame(Rotation.from_euler("x", -90.0, degrees=True), np.array([1600.0, -200.0, 1069.0]))
    roll_only = Rotation.from_euler("x", 5.0, degrees=True).apply([0, 0, -1.0])
    with pytest.raises(AlignError, match="would need roll"):
        aligned_pose(start, roll_only, [0, 0, 85.0], sideways)


@settings(max_examples=80, deadline=None)
@given(
    pitch0=st.floats(-5, 5),
    yaw0=st.floats(-10, 10),
    dp=st.floats(-8, 8),
    dy=st.floats(-8, 8),
    tool_pitch=st.floats(-100, -80),
    tool_yaw=st.floats(-20, 20),
)
def test_pitch_yaw_solution_aligns_the_axis(pitch0, yaw0, dp, dy, tool_pitch, tool_yaw):
    v = Rotation.from_euler("xyz", [0, tool_pitch, tool_yaw], degrees=True).apply([0, 0, -1.0])
    target = np.array([0, 0, 0, pitch0 + dp, yaw0 + dy])
    m = PosePlatform.rotation(target).inv().apply(v)  # a panel normal the platform can align
    pitch, yaw = pitch_yaw_aligning(m, v, pitch0, yaw0)
    got = PosePlatform.rotation(np.array([0, 0, 0, pitch, yaw])).apply(m)
    np.testing.assert_allclose(got, v, atol=1e-9)
    assert abs(pitch - pitch0) < 30 and abs(yaw - yaw0) < 30


@settings(max_examples=50, deadline=None)
@given(tilt=st.floats(0.0, 8.0), az=st.floats(0, 360), px=st.floats(-2, 2), py=st.floats(-2, 2))
def test_aligned_pose_pivots_about_the_drilling_point(cfg, tilt, az, px, py):
    platform_pose = np.array([1600.0, 10.0, 1050.0, 1.0, -2.0])
    tool = ToolFrame.from_config(cfg.laser)
    axis = [np.cos(np.radians(az)), np.sin(np.radians(az)), 0.0]
    n = Rotation.from_rotvec(np.radians(tilt) * np.array(axis)).apply([0, 0, -1.0])
    point = np.array([px, py, 85.0])
    new = aligned_pose(platform_pose, n, point, tool)
    r0, r1 = PosePlatform.rotation(platform_pose), PosePlatform.rotation(new)
    p_a = tool.point_to_A(point)
    # The panel point at the drilling point stays put, and the panel normal lands on the tool axis.
    in_target = r0.inv().apply(p_a - platform_pose[:3])
    np.testing.assert_allclose(new[:3] + r1.apply(in_target), p_a, atol=1e-9)
    n_after = r1.apply(r0.inv().apply(tool.rotation.apply(n)))
    np.testing.assert_allclose(n_after, tool.rotation.apply([0, 0, -1.0]), atol=1e-9)


def test_zenoh_normals_waits_for_a_fresh_valid_message():
    import socket
    import threading
    import time

    from gateway.align import ZenohNormals
    from gateway.config import load_config
    from gateway.messaging import KeySpace, encode, open_session

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    zcfg = load_config(overrides={"zenoh": {"endpoint": f"tcp/127.0.0.1:{port}"}})
    keys = KeySpace(zcfg.cell_id)
    with open_session(zcfg, hub=True) as hub:
        normals = ZenohNormals(hub, keys)
        pub = hub.declare_publisher(keys.laser_normal)
        stale = LaserNormal(
            stamp=1.0,
            seq=0,
            normal=[0, 0, -1.0],
            tilt_deg=0.0,
            residual_mm=0.0,
            valid=True,
            reason="ok",
            method="plane",
            point_mm=[0, 0, 85.0],
        )

        def later():
            time.sleep(0.3)
            pub.put(encode(stale))  # measured long ago: ignored
            pub.put(b'{"stamp": 1}')  # invalid: counted
            pub.put(encode(stale.model_copy(update={"stamp": time.time(), "seq": 1, "tilt_deg": 0.2})))

        threading.Thread(target=later, daemon=True).start()
        got = normals.measure(5.0)
        assert got.seq == 1 and got.tilt_deg == 0.2 and normals.rejected == 1
        with pytest.raises(TimeoutError, match=r"within 0\.2 s"):
            normals.measure(0.2)
        normals.close()


@settings(max_examples=50, deadline=None)
@given(
    pose=st.tuples(
        st.floats(1500, 1700), st.floats(-50, 50), st.floats(1000, 1200), st.floats(-4, 4), st.floats(-15, 15)
    ),
    local=st.tuples(st.floats(-20, 20), st.floats(-20, 20)),
)
def test_panel_in_tool_frame_matches_the_chain_through_A(cfg, pose, local):
    from vision.laser.sim import surface_in_tool

    tool = ToolFrame.from_config(cfg.laser)
    panel = Surface.plate(
        rotation=FACE_X * Rotation.from_euler("x", 2.0, degrees=True), translation=[1.0, 2.0, 3.0]
    )
    pose = np.array(pose)
    placed = surface_in_tool(panel, pose, tool.rotation, tool.position)
    x_local = np.array([*local, 0.0])
    x_target = panel.rotation.apply(x_local) + panel.translation
    x_a = PosePlatform.rotation(pose).apply(x_target) + pose[:3]
    x_tool = tool.rotation.inv().apply(x_a - tool.position)
    np.testing.assert_allclose(placed.rotation.apply(x_local) + placed.translation, x_tool, atol=1e-9)
