"""Simulated panels: beam-quadric intersection at any pose, normals, features, sensor effects."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from vision.laser.sensors import SensorArray, SimulatedSensors
from vision.laser.surfaces import Feature, Surface, facing_pose

angles = st.floats(-12.0, 12.0)


def _f_local(surface: Surface, x) -> float:
    xl = surface.to_local(x)
    return float(xl @ surface.Q @ xl + 2 * surface.b @ xl + surface.c)


@settings(max_examples=60, deadline=None)
@given(
    kind=st.sampled_from(["plate", "sphere", "cylinder"]),
    radius=st.floats(150.0, 5000.0) | st.floats(-5000.0, -150.0),
    tilt=angles,
    az=st.floats(0.0, 360.0),
    standoff=st.floats(70.0, 140.0),
    dx=st.floats(-5.0, 5.0),
)
def test_hit_lies_on_surface_and_on_beam(kind, radius, tilt, az, standoff, dx):
    rot, t = facing_pose(standoff, tilt, az, (dx, -dx))
    surf = (
        Surface.plate(rotation=rot, translation=t)
        if kind == "plate"
        else getattr(Surface, kind)(radius, rotation=rot, translation=t)
    )
    o = np.array([[40.0, 0, 0], [0, -40.0, 0]])
    u = np.array([[-0.316228, 0, 0.948683], [0, 0.316228, 0.948683]])
    dist = surf.intersect(o, u)
    assert np.isfinite(dist).all() and (dist > 0).all()
    for oi, ui, li in zip(o, u, dist):
        assert abs(_f_local(surf, oi + li * ui)) < 1e-6 * max(1.0, abs(radius))
    n = surf.normal_at(surf.drill_point())
    assert n[2] < 0 and abs(np.linalg.norm(n) - 1) < 1e-12


def test_sphere_analytic_distance_and_normal():
    surf = Surface.sphere(500.0, rotation=facing_pose(100.0)[0], translation=[0, 0, 100.0])
    # On the axis the convex sphere is first met at its apex, with the normal straight back.
    assert surf.intersect(np.zeros(3), [0, 0, 1.0]) == pytest.approx(100.0)
    np.testing.assert_allclose(surf.normal_at([0, 0, 100.0]), [0, 0, -1.0], atol=1e-12)
    # 10 mm off-axis the convex surface is farther by the sagitta, the normal tilted by asin(10/500).
    dist = surf.intersect(np.array([10.0, 0, 0]), [0, 0, 1.0])
    assert dist == pytest.approx(100.0 + 500.0 - np.sqrt(500.0**2 - 100.0), rel=1e-12)
    n = surf.normal_at([10.0, 0, dist])
    assert np.degrees(np.arccos(-n[2])) == pytest.approx(np.degrees(np.arcsin(10 / 500)), rel=1e-9)


def test_cylinder_is_straight_along_its_axis():
    rot, t = facing_pose(90.0)
    surf = Surface.cylinder(200.0, rotation=rot, translation=t)
    axis_tool = rot.apply([1.0, 0, 0])
    dist = surf.intersect(np.array([axis_tool * 10, -axis_tool * 10]), [0, 0, 1.0])
    np.testing.assert_allclose(dist, 90.0, atol=1e-9)


def test_general_quadric_matches_sphere():
    rot, t = facing_pose(95.0, 4.0, 30.0)
    q = Surface.quadric(np.eye(3), [0, 0, 300.0], 0.0, rotation=rot, translation=t)
    s = Surface.sphere(300.0, rotation=rot, translation=t)
    o = np.array([[20.0, 5, 0], [-20.0, 5, 0]])
    u = np.array([[0, 0, 1.0], [0.1, 0, 0.995]])
    np.testing.assert_allclose(q.intersect(o, u), s.intersect(o, u), rtol=1e-12)


def test_miss_is_nan():
    surf = Surface.sphere(10.0, rotation=facing_pose(100.0)[0], translation=[0, 0, 100.0])
    assert np.isnan(surf.intersect(np.array([50.0, 0, 0]), [0, 0, 1.0]))


def test_placed_round_trip():
    rot = Rotation.from_euler("xyz", [10, -20, 30], degrees=True)
    surf = Surface.plate().placed(rot, [1.0, 2.0, 3.0])
    x = np.array([4.0, -5.0, 6.0])
    np.testing.assert_allclose(rot.apply(surf.to_local(x)) + np.array([1.0, 2.0, 3.0]), x, atol=1e-12)


def test_sensor_effects_noise_range_and_spikes(cfg):
    nominal = SensorArray.nominal(cfg.laser)
    rot, t = facing_pose(85.0)
    plate = Surface.plate(rotation=rot, translation=t)
    exact = SimulatedSensors(nominal).read(plate)
    np.testing.assert_allclose(exact, 85.0 / 0.948683, rtol=1e-6)
    noisy = SimulatedSensors(nominal, noise_mm=0.002, rng=np.random.default_rng(1)).read(plate)
    assert 0 < np.abs(noisy - exact).max() < 0.01
    lin = SimulatedSensors(nominal, linearity_fso=0.0002).read(plate)
    assert 0 < np.abs(lin - exact).max() <= 0.0002 * 80.0 + 1e-12
    far = Surface.plate(rotation=rot, translation=[0, 0, 200.0])
    assert np.isnan(SimulatedSensors(nominal).read(far)).all()  # beyond the 160 mm range
    spot1 = nominal.spots(exact)[0]
    centre = tuple(plate.to_local(spot1))
    head = plate.with_features(Feature(centre, 2.0, "head", 0.1))
    hole = plate.with_features(Feature(centre, 2.0, "hole", None))
    r_head = SimulatedSensors(nominal).read(head)
    assert r_head[0] == pytest.approx(exact[0] - 0.1 / 0.948683, abs=1e-6)
    np.testing.assert_allclose(r_head[1:], exact[1:])
    r_hole = SimulatedSensors(nominal).read(hole)
    assert np.isnan(r_hole[0]) and np.isfinite(r_hole[1:]).all()
