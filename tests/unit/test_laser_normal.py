"""Normal estimation: accuracy per method on flat, cylindrical and spherical panels; validity flags."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gateway.config.laser import PanelConfig
from gateway.messaging import MessageError, decode, encode
from gateway.messaging.laser import LaserNormal, LaserRaw
from vision.laser.normal import NormalEstimator, curvature_residual, fit_plane, tilt_deg
from vision.laser.sensors import SimulatedSensors
from vision.laser.service import normal_message, raw_message
from vision.laser.surfaces import Feature, Surface, facing_pose

TILTS = [(0.0, 0.0), (4.0, 30.0), (8.0, 135.0), (10.0, 250.0)]


@pytest.fixture(scope="module")
def sim(cfg):
    return SimulatedSensors.from_config(cfg.laser, seed=4)


def _panel(shape, radius, tilt, az):
    rot, t = facing_pose(85.0, tilt, az)
    if shape == "plate":
        return Surface.plate(rotation=rot, translation=t), PanelConfig()
    axis = list(rot.apply([1.0, 0.0, 0.0]))
    return getattr(Surface, shape)(radius, rotation=rot, translation=t), PanelConfig(
        shape=shape, radius_mm=radius, axis=axis
    )


def _worst_error(sim, method, shape, radius, noise_mm=0.001):
    rng = np.random.default_rng(0)
    noisy = SimulatedSensors(sim.truth, noise_mm=noise_mm, rng=rng)
    worst = 0.0
    for tilt, az in TILTS:
        surf, panel = _panel(shape, radius, tilt, az)
        est = NormalEstimator(sim.truth, method, panel=panel).estimate(noisy.read(surf))
        assert est.normal is not None and est.normal[2] < 0
        truth = surf.normal_at(surf.drill_point())
        worst = max(worst, np.degrees(np.arccos(min(1.0, est.normal @ truth))))
        assert est.tilt_deg == pytest.approx(tilt, abs=1.0)
    return worst


# Bounds (deg, worst of four tilts up to 10 deg, 1 um noise, sensors with mounting errors). The plane's
# error on a curved panel is the normal's change between the drilling point and where the spots are
# centred (a few mm apart with mounting errors); only the known-radius model removes it.
@pytest.mark.parametrize(
    ("shape", "radius", "bounds"),
    [
        ("plate", None, {"plane": 0.02, "mls": 0.02, "quadric": 0.02}),
        ("sphere", 500.0, {"plane": 0.25, "mls": 0.25, "quadric": 0.25, "radius": 0.02}),
        ("cylinder", 500.0, {"plane": 0.3, "mls": 0.2, "quadric": 0.2, "radius": 0.02}),
        ("sphere", 200.0, {"plane": 0.6, "radius": 0.05}),
        ("cylinder", 200.0, {"plane": 0.8, "mls": 0.5, "radius": 0.05}),
    ],
)
def test_normal_within_bounds(sim, shape, radius, bounds):
    for method, bound in bounds.items():
        assert _worst_error(sim, method, shape, radius) < bound, method


def test_curvature_correction_beats_the_plane(sim):
    assert _worst_error(sim, "radius", "sphere", 200.0) < 0.2 * _worst_error(sim, "plane", "sphere", 200.0)


def test_least_squares_plane_is_the_smallest_eigenvector():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(50, 3)) * [30.0, 20.0, 0.01]
    _, n, evals = fit_plane(pts)
    np.testing.assert_allclose(abs(n[2]), 1.0, atol=1e-4)
    assert n[2] < 0 and evals[0] < 1e-2 * evals[1]
    assert tilt_deg(np.array([0.0, 0.0, -1.0])) == 0.0


def test_spike_on_fastener_head_is_flagged(sim):
    surf, _ = _panel("plate", None, 3.0, 20.0)
    clean = sim.truth.spots(SimulatedSensors(sim.truth).read(surf))
    head = surf.with_features(Feature(tuple(surf.to_local(clean[1])), 2.0, "head", 0.2))
    r = SimulatedSensors(sim.truth).read(head)
    est = NormalEstimator(sim.truth, "plane").estimate(r)
    assert not est.valid and "plane residual" in est.reason and "fastener head" in est.reason
    assert est.residual_mm > 0.02
    ok = NormalEstimator(sim.truth, "plane").estimate(SimulatedSensors(sim.truth).read(surf))
    assert ok.valid and ok.reason == "ok" and ok.residual_mm < 1e-6


@pytest.mark.parametrize("shape", ["sphere", "cylinder"])
@pytest.mark.parametrize("radius", [2000.0, -2000.0])
def test_ordinary_skin_is_valid_with_the_shipped_config(cfg, sim, shape, radius):
    """R2000 (either sign, any cylinder axis, tilts to 10 deg) passes the plane residual check."""
    rng = np.random.default_rng(1)
    noisy = SimulatedSensors(sim.truth, noise_mm=0.001, rng=rng)
    estimator = NormalEstimator.from_config(cfg.laser, sim.truth)
    errors = []
    for tilt, az in TILTS:
        for turn in (0.0, 35.0, 90.0):
            rot, t = facing_pose(85.0, tilt, az)
            rot = rot * Rotation.from_euler("z", turn, degrees=True)
            surf = getattr(Surface, shape)(radius, rotation=rot, translation=t)
            est = estimator.estimate(noisy.read(surf))
            assert est.valid, est.reason
            truth = surf.normal_at(surf.drill_point())
            errors.append(np.degrees(np.arccos(min(1.0, est.normal @ truth))))
    # The plane's normal belongs where the spots are centred, ~1 mm off the drilling point at 10 deg.
    assert np.sqrt(np.mean(np.square(errors))) < 0.05 and max(errors) < 0.08


def test_curvature_residual_is_the_worst_case_of_a_panel():
    """The allowance bounds (and for the worst cylinder attains) the plane residual at radius R."""
    spots = np.array([[11.0, 0.3, 0.0], [0.2, 12.0, 0.0], [-12.5, 0.0, 0.0], [0.0, -11.5, 0.0]])
    m, n = spots.mean(axis=0), np.array([0.0, 0.0, -1.0])
    allowed = curvature_residual(spots, m, n) / 1000.0
    worst = 0.0
    for angle in np.linspace(0.0, np.pi, 181):
        for sign in (1.0, -1.0):
            a = np.array([np.cos(angle), np.sin(angle)])
            bent = spots.copy()
            bent[:, 2] = sign * 0.5 * ((spots[:, :2] @ a) ** 2) / 1000.0  # cylinder R1000
            rms = np.sqrt(fit_plane(bent)[2][0] / 4)
            assert rms <= allowed * (1 + 1e-3)
            worst = max(worst, rms)
    assert worst > 0.98 * allowed


def test_refusal_names_curvature_or_an_outlying_spot(cfg, sim):
    estimator = NormalEstimator.from_config(cfg.laser, sim.truth)
    rot, t = facing_pose(85.0, 3.0, 20.0)
    tight = estimator.estimate(
        SimulatedSensors(sim.truth).read(Surface.cylinder(600.0, rotation=rot, translation=t))
    )
    assert (
        not tight.valid
        and "likely curvature" in tight.reason
        and "laser.validity.min_radius_mm" in tight.reason
    )
    surf = Surface.plate(rotation=rot, translation=t)
    spots = sim.truth.spots(SimulatedSensors(sim.truth).read(surf))
    head = surf.with_features(Feature(tuple(surf.to_local(spots[1])), 2.0, "head", 1.0))
    spike = estimator.estimate(SimulatedSensors(sim.truth).read(head))
    assert not spike.valid and "likely an outlying spot" in spike.reason


def test_hole_and_out_of_range_are_flagged(sim):
    surf, _ = _panel("plate", None, 0.0, 0.0)
    spots = sim.truth.spots(SimulatedSensors(sim.truth).read(surf))
    hole = surf.with_features(Feature(tuple(surf.to_local(spots[2])), 2.5, "hole", None))
    est = NormalEstimator(sim.truth).estimate(SimulatedSensors(sim.truth).read(hole))
    assert not est.valid and est.reason.startswith("sensor 3: no reading") and est.normal is None
    readings = SimulatedSensors(sim.truth).read(surf)
    readings[0] = 170.0
    est = NormalEstimator(sim.truth).estimate(readings)
    assert not est.valid and est.reason.startswith("sensor 1: reading 170 mm is outside the range 80-160 mm")
    assert "laser.standoff_mm" in est.reason
    est = NormalEstimator(sim.truth).estimate(readings[:3])
    assert not est.valid and "expected 4 readings" in est.reason


def test_beams_crossing_is_refused(sim):
    cross, _ = _panel("plate", None, 0.0, 0.0)
    from vision.laser.sensors import SensorArray

    layout = SensorArray(
        np.array([[40.0, 0, 0], [0, 40.0, 0], [-40.0, 0, 0], [0, -40.0, 0]]),
        np.array([[-1, 0, 3.0], [0, -1, 3.0], [1, 0, 3.0], [0, 1, 3.0]]) / np.sqrt(10.0),
    )
    at_crossing = Surface.plate(rotation=cross.rotation, translation=[0, 0, 120.0])
    est = NormalEstimator(layout).estimate(SimulatedSensors(layout).read(at_crossing))
    assert not est.valid and "collinear or coincident" in est.reason


def test_tilt_limit_and_method_checks(sim, cfg):
    surf, _ = _panel("plate", None, 10.0, 0.0)
    r = SimulatedSensors(sim.truth).read(surf)
    from gateway.config.laser import NormalValidityConfig

    est = NormalEstimator(sim.truth, validity=NormalValidityConfig(max_tilt_deg=5.0)).estimate(r)
    assert not est.valid and est.reason.startswith("tilt 10.00 deg > 5 deg")
    with pytest.raises(ValueError, match=r"needs laser\.panel"):
        NormalEstimator(sim.truth, "radius")
    with pytest.raises(ValueError, match="unknown normal method"):
        NormalEstimator(sim.truth, "cross")


def test_messages_validate(sim):
    surf, _ = _panel("plate", None, 2.0, 0.0)
    est = NormalEstimator(sim.truth).estimate(SimulatedSensors(sim.truth).read(surf))
    msg = normal_message(est, 12.5, 3, raw_seq=9)
    back = decode(LaserNormal, encode(msg))
    assert back == msg and back.valid and back.stamp == 12.5
    raw = raw_message(np.array([90.0, np.nan, 91.0, 92.0]), 1.0, 0)
    assert decode(LaserRaw, encode(raw)).readings_mm == [90.0, None, 91.0, 92.0]
    with pytest.raises(MessageError, match="readings_mm"):
        decode(LaserRaw, b'{"stamp": 1, "seq": 0, "readings_mm": [1, 2, 3]}')
    with pytest.raises(MessageError, match="unit vector"):
        decode(
            LaserNormal,
            b'{"stamp":1,"seq":0,"normal":[0,0,-2],"tilt_deg":0,"residual_mm":0,'
            b'"valid":false,"reason":"x","method":"plane"}',
        )
    with pytest.raises(MessageError, match="valid normal needs"):
        decode(
            LaserNormal,
            b'{"stamp":1,"seq":0,"normal":null,"tilt_deg":null,"residual_mm":null,'
            b'"valid":true,"reason":"ok","method":"plane"}',
        )
