"""Calibration: recovery of simulated sensors, refusals on degenerate data, the CSV contract."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.config.laser import CalibrationLimitsConfig
from vision.laser.calibration import CalibrationRefused, calibrate, calibration_from_json
from vision.laser.planes import PlaneData, parse_planes_csv, planes_csv
from vision.laser.planner import plan_poses
from vision.laser.sensors import SensorArray, SimulatedSensors
from vision.laser.sim import simulate_planes

RANGE = (80.0, 160.0)


@pytest.fixture(scope="module")
def rig(cfg):
    nominal = SensorArray.nominal(cfg.laser)
    sim = SimulatedSensors.from_config(cfg.laser, seed=3)
    working = (85.0 - sim.truth.origins[:, 2]) / sim.truth.directions[:, 2]
    return nominal, sim, working


def _errors(cal_sensors, truth, working):
    spot = np.linalg.norm(cal_sensors.spots(working) - truth.spots(working), axis=1)
    u = cal_sensors.directions / np.linalg.norm(cal_sensors.directions, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(np.sum(u * truth.directions, axis=1), -1, 1)))
    return spot, ang


def test_noise_free_recovery_is_exact(rig):
    nominal, sim, working = rig
    exact = SimulatedSensors(sim.truth)  # no reading noise either
    data = simulate_planes(exact, plan_poses(nominal, 12).poses, 0.0, 0.0, np.random.default_rng(0))
    for method in ("lsq", "paper6"):
        limits = CalibrationLimitsConfig(min_poses=6)
        cal = calibrate(data, RANGE, method, limits, working)
        spot, ang = _errors(cal.sensors, sim.truth, working)
        assert spot.max() < 1e-6 and ang.max() < 1e-6, method
        np.testing.assert_allclose(cal.sensors.origins, sim.truth.origins, atol=1e-6)


def test_thirty_poses_with_tracker_noise_meet_the_targets(rig):
    """5 um / 0.005 deg tracker noise, 30 planned poses: spot within 15 um, direction within 0.1 deg
    (the bench shows the RMS over many trials: about 9 um and 0.02 deg); paper6 is far worse."""
    nominal, sim, working = rig
    data = simulate_planes(
        sim, plan_poses(nominal, 30, working_standoff_mm=85.0).poses, 0.005, 0.005, np.random.default_rng(11)
    )
    cal = calibrate(data, RANGE, "lsq", None, working)
    spot, ang = _errors(cal.sensors, sim.truth, working)
    assert spot.max() < 0.015 and ang.max() < 0.1
    assert 0.002 < cal.rms_mm < 0.008  # the tracker's 5 um shows up as the residual
    assert cal.condition < 10
    assert all(f.spot_sigma_mm < 0.01 and f.direction_sigma_deg < 0.1 for f in cal.fits)
    np.testing.assert_allclose(np.linalg.norm(cal.sensors.directions, axis=1), 1.0, atol=1e-12)
    six = calibrate(data, RANGE, "paper6", None, working)
    spot6, ang6 = _errors(six.sensors, sim.truth, working)
    assert spot6.mean() > 2 * spot.mean() and ang6.mean() > 2 * ang.mean()


def test_json_round_trip(rig):
    nominal, sim, _ = rig
    data = simulate_planes(sim, plan_poses(nominal, 30).poses, 0.001, 0.001, np.random.default_rng(2))
    cal = calibrate(data, RANGE)
    obj = cal.to_json()
    assert {"sensors", "rms_mm", "condition"} <= set(obj)
    assert set(obj["sensors"][0]) >= {"origin_mm", "direction"}
    back = calibration_from_json(obj)
    np.testing.assert_allclose(back.origins, cal.sensors.origins)
    with pytest.raises(ValueError, match="sensors"):
        calibration_from_json({"sensors": obj["sensors"][:3]})
    bad = dict(obj, sensors=[dict(s) for s in obj["sensors"]])
    bad["sensors"][2]["direction"] = [0, "x", 1]
    with pytest.raises(ValueError, match=r"sensors\[2\]\.direction"):
        calibration_from_json(bad)


# -- refusals -----------------------------------------------------------------------------------
def _data(rig, **kw):
    nominal, sim, _ = rig
    return simulate_planes(sim, plan_poses(nominal, 30, **kw).poses, 0.002, 0.002, np.random.default_rng(5))


def test_refuses_too_few_poses(rig):
    data = _data(rig)
    with pytest.raises(CalibrationRefused, match="too few poses: 8 < 10"):
        calibrate(data.subset(slice(0, 8)), RANGE)
    with pytest.raises(CalibrationRefused, match="needs 6"):
        calibrate(data.subset(slice(0, 5)), RANGE, "paper6")


def test_refuses_no_tilt_and_tilt_about_one_axis(rig):
    _, sim, _ = rig
    from vision.laser.planner import PlatePose

    flat = [PlatePose(0.0, 0.0, z, ()) for z in np.linspace(85, 140, 12)]
    data = simulate_planes(sim, flat, 0.001, 0.0, np.random.default_rng(1))
    with pytest.raises(CalibrationRefused, match="too little tilt variation about any axis"):
        calibrate(data, RANGE)
    one_axis = [PlatePose(t, 0.0, z, ()) for t, z in zip(np.linspace(-15, 15, 12), np.linspace(85, 140, 12))]
    data = simulate_planes(sim, one_axis, 0.001, 0.0, np.random.default_rng(1))
    with pytest.raises(CalibrationRefused, match="about a second axis"):
        calibrate(data, RANGE)


def test_refuses_no_standoff_variation(rig):
    _, sim, _ = rig
    from vision.laser.planner import PlatePose

    poses = [PlatePose(6.0, az, 100.0, ()) for az in np.linspace(0, 360, 12, endpoint=False)]
    data = simulate_planes(sim, poses, 0.001, 0.0, np.random.default_rng(1))
    with pytest.raises(CalibrationRefused, match="too little stand-off variation"):
        calibrate(data, RANGE)


def test_refuses_ill_conditioned_design(rig):
    data = _data(rig)
    with pytest.raises(CalibrationRefused, match=r"sensor \d: condition number .* > 1.5"):
        calibrate(data, RANGE, limits=CalibrationLimitsConfig(max_condition=1.5))


def test_refuses_poorly_determined_sensors(rig):
    data = _data(rig)
    with pytest.raises(CalibrationRefused, match="poorly determined"):
        calibrate(data, RANGE, limits=CalibrationLimitsConfig(max_spot_sigma_mm=1e-5))


def test_refuses_inconsistent_data(rig):
    data = _data(rig)
    shuffled = PlaneData(data.normals, data.d, np.roll(data.readings, 1, axis=0))
    with pytest.raises(CalibrationRefused, match="inconsistent data"):
        calibrate(shuffled, RANGE)
    one_bad = data.readings.copy()
    one_bad[7, 2] += 0.5  # a plate knocked between tracker and readings
    with pytest.raises(CalibrationRefused, match="inconsistent data: sensor 3"):
        calibrate(PlaneData(data.normals, data.d, one_bad), RANGE)


def test_refuses_out_of_range_and_unknown_method(rig):
    data = _data(rig)
    with pytest.raises(ValueError, match=r"pose 1: reading l1 = .* outside the measuring range 90-160"):
        calibrate(data, (90.0, 160.0)) if data.readings[0, 0] < 90 else calibrate(
            PlaneData(data.normals, data.d, np.where(np.arange(4) == 0, 85.0, data.readings)), (90.0, 160.0)
        )
    with pytest.raises(ValueError, match="unknown calibration method"):
        calibrate(data, RANGE, "svd")


# -- CSV contract -------------------------------------------------------------------------------
finite = st.floats(-1e4, 1e4, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(*(finite,) * 4, *(st.floats(80, 160),) * 4), min_size=1, max_size=20))
def test_csv_round_trip(rows):
    rows = [r for r in rows if np.linalg.norm(r[:3]) > 1e-3]
    if not rows:
        return
    arr = np.array(rows)
    norm = np.linalg.norm(arr[:, :3], axis=1)
    data = PlaneData(arr[:, :3] / norm[:, None], arr[:, 3] / norm, arr[:, 4:])
    back = parse_planes_csv(planes_csv(data))
    np.testing.assert_allclose(back.normals, data.normals, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(back.d, data.d, rtol=1e-14, atol=1e-12)
    np.testing.assert_array_equal(back.readings, data.readings)


@settings(max_examples=200, deadline=None)
@given(st.text(alphabet="abcdl1234,.-e \nnaNinf", max_size=200))
def test_csv_parser_never_fails_other_than_valueerror(text):
    try:
        data = parse_planes_csv(text)
    except ValueError as exc:
        assert "\n" not in str(exc)
    else:
        assert np.isfinite(data.readings).all() and np.isfinite(data.normals).all()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty"),
        ("a,b,c,d,l1,l2,l3\n", r"lacks column\(s\) l4"),
        ("a,b,c,d,l1,l2,l3,l4\n", "no data rows"),
        ("a,b,c,d,l1,l2,l3,l4\n0,0,1,90,95,95,95\n", "row 2 has 7 fields"),
        ("a,b,c,d,l1,l2,l3,l4\n0,0,1,90,95,x,95,95\n", "row 2, column l2: not a number"),
        ("a,b,c,d,l1,l2,l3,l4\n0,0,1,90,95,nan,95,95\n", "row 2, column l2: must be finite"),
        ("a,b,c,d,l1,l2,l3,l4\n0,0,0,90,95,95,95,95\n", "pose 1: plane normal"),
    ],
)
def test_csv_errors_name_the_problem(text, message):
    with pytest.raises(ValueError, match=message):
        parse_planes_csv(text)


def test_csv_columns_in_any_order():
    data = parse_planes_csv("l1,l2,l3,l4,d,c,b,a\n91,92,93,94,-80,-2,0,0\n")
    np.testing.assert_allclose(data.normals, [[0, 0, -1]])
    np.testing.assert_allclose(data.d, [-40.0])
    np.testing.assert_allclose(data.readings, [[91, 92, 93, 94]])


def test_forty_poses_meet_the_targets_with_honest_sigmas(cfg, rig):
    """40 poses to 20 deg, tracker 5 um / 0.005 deg, readings 1 um: spot <= 10 um, beam <= 0.05 deg,
    and each beam's reported sigma matches its error (the tracker's plane error is in the model)."""
    nominal, _, _ = rig
    rng = np.random.default_rng(11)
    plan = plan_poses(nominal, 40, tilt_max_deg=20.0, working_standoff_mm=85.0)
    spots, angles, z = [], [], []
    for _ in range(8):
        truth = nominal.perturbed(0.2, 0.5, rng)
        data = simulate_planes(SimulatedSensors(truth, 0.001, 0.0, rng), plan.poses, 0.005, 0.005, rng)
        working = (85.0 - truth.origins[:, 2]) / truth.directions[:, 2]
        cal = calibrate(data, RANGE, working_readings=working)
        spot, ang = _errors(cal.sensors, truth, working)
        spots += list(spot)
        angles += list(ang)
        z += list(spot / [f.spot_sigma_mm for f in cal.fits]) + list(
            ang / [f.direction_sigma_deg for f in cal.fits]
        )
    assert np.sqrt(np.mean(np.square(spots))) < 0.010
    assert np.sqrt(np.mean(np.square(angles))) < 0.02
    # 3-D spot and 2-D direction errors over their 1-sigma (trace): RMS near 1 when honest.
    assert 0.5 < np.sqrt(np.mean(np.square(z))) < 1.6
