"""Pose measurement on rendered images at known poses: bounds per stage, and invalid images."""

from __future__ import annotations

import numpy as np
import pytest

from vision.camera import R_CB, Camera, axis_angle_deg, rotation_from_rpy
from vision.ellipse import estimate
from vision.measure import PoseMeter
from vision.render import Effects, plane_of, render_frame
from vision.target import RingTarget

# Ground-truth poses [x, y, z, roll, pitch, yaw] in frame B; the camera is at x = 4000 mm.
POSES = {
    "2m_tilted": [2000.0, 12.0, -7.0, 25.0, 2.0, -1.5],
    "1m_offset": [3000.0, -25.0, 18.0, 0.0, -3.0, 4.0],
    "3m_head_on": [1000.0, 5.0, 5.0, 0.0, 0.3, 0.2],
}
# Per-stage bounds (lateral = y, z in frame B; depth = x; tilt = angle between axes). The tilt
# bound grows with distance D as the tilt information does, ~ D^2.5 (perspective shift ~ 1/D^2,
# edge length ~ 1/D): stated at 2 m, floored at 0.03 deg.
BOUNDS = {
    "ellipse": {"lateral_mm": 0.05, "depth_mm": 3.0, "tilt_deg_2m": 0.25},
    "lowrank": {"lateral_mm": 0.05, "depth_mm": 0.5, "tilt_deg_2m": 0.1},
}


def tilt_bound(stage: str, pose) -> float:
    d = 4000.0 - pose[0]
    return max(0.03, BOUNDS[stage]["tilt_deg_2m"] * (d / 2000.0) ** 2.5)


def errors(result, pose):
    assert result.valid, result.reason
    e = np.array(result.position_mm) - pose[:3]
    R = rotation_from_rpy(0.0, *result.rpy_deg[1:])
    return {
        "lateral_mm": float(np.hypot(e[1], e[2])),
        "depth_mm": float(abs(e[0])),
        "tilt_deg": axis_angle_deg(R[:, 0], rotation_from_rpy(*pose[3:])[:, 0]),
    }


@pytest.fixture(scope="module")
def meter(cfg):
    return PoseMeter.from_config(cfg)


@pytest.fixture(scope="module")
def images(cfg):
    rng = np.random.default_rng(7)
    return {k: render_frame(cfg, p, rng, Effects(noise=2.0, blur=1.0)) for k, p in POSES.items()}


@pytest.mark.parametrize("stage", ["ellipse", "lowrank"])
@pytest.mark.parametrize("name", list(POSES))
def test_known_pose_recovered_within_stage_bounds(meter, images, name, stage):
    result = meter.measure(images[name], refine_stage=stage == "lowrank")
    assert result.stage == stage
    assert result.rpy_deg[0] is None  # roll is not measured
    err = errors(result, POSES[name])
    assert err["lateral_mm"] < BOUNDS[stage]["lateral_mm"], (name, stage, err)
    assert err["depth_mm"] < BOUNDS[stage]["depth_mm"], (name, stage, err)
    assert err["tilt_deg"] < tilt_bound(stage, POSES[name]), (name, stage, err)


def test_refinement_improves_tilt_on_average(meter, images):
    e1 = [errors(meter.measure(images[k], refine_stage=False), POSES[k])["tilt_deg"] for k in POSES]
    e2 = [errors(meter.measure(images[k]), POSES[k])["tilt_deg"] for k in POSES]
    assert np.sqrt(np.mean(np.square(e2))) < np.sqrt(np.mean(np.square(e1)))


def test_eccentricity_correction_reduces_centre_error(cfg):
    """Under tilt the ellipse centres are not the image of the circle centre: at 500 mm and 5 deg
    the naive centre is pixels off, the pole-polar centre is not."""
    cam, tgt = Camera.from_config(cfg), RingTarget.from_config(cfg)
    pose = [3500.0, 4.0, -3.0, 0.0, 5.0, 0.0]
    img = render_frame(cfg, pose, np.random.default_rng(1), Effects(noise=2.0, blur=1.0))
    est = estimate(img, tgt, cam)
    truth = cam.project(plane_of(pose, cam).X0)
    naive = np.linalg.norm(est.naive_centre_px - truth)
    corrected = np.linalg.norm(est.centre_px - truth)
    assert naive > 1.0
    assert corrected < 0.05 * naive


def test_tracking_follows_a_moving_target(cfg, meter):
    rng = np.random.default_rng(3)
    pose = np.array([2000.0, 3.0, 4.0, 0.0, 2.0, 2.0])
    meter.measure(render_frame(cfg, pose, rng, Effects()))
    for _ in range(3):
        pose = np.add(pose, [10.0, 0.2, -0.1, 0.0, 0.02, -0.02])  # 10 mm closer per frame
        r = meter.track(render_frame(cfg, pose, rng, Effects()))
        assert r.stage == "track"
        err = errors(r, pose)
        assert err["lateral_mm"] < 0.05 and err["depth_mm"] < 0.5 and err["tilt_deg"] < 0.15, err


def test_occlusion_and_clutter_tolerated(cfg, meter):
    pose = [2000.0, 0.0, 0.0, 0.0, 1.0, 1.0]
    img = render_frame(cfg, pose, np.random.default_rng(4), Effects(occlusion=0.1, clutter=15, gradient=0.1))
    err = errors(meter.measure(img), pose)
    assert err["lateral_mm"] < 0.1 and err["tilt_deg"] < 0.3, err


def test_an_occluder_that_draws_one_rings_conic_astray_sets_only_that_ring_aside(cfg, meter):
    # A frame of the bench (1 m, a sixth of the plate occluded): the 135 mm ring's conic followed
    # the occluder's edge (1.7 px RMS, six others at 0.03 px) and the frame was refused.
    pose = [3000.0, 0.032, -4.406, -1.991, -2.052, 0.984]
    fx = Effects(noise=2.0, blur=1.04, gradient=0.1, clutter=12, occlusion=0.169)
    r = meter.measure(render_frame(cfg, pose, np.random.default_rng(0), fx))
    assert r.valid, r.reason
    assert r.details["edges_used"] == 6
    err = errors(r, pose)
    assert err["lateral_mm"] < 0.01 and err["tilt_deg"] < 0.01, err


@pytest.mark.parametrize(
    ("make", "reason"),
    [
        (lambda cfg: np.full((1536, 2048), 128, np.uint8), "empty"),
        (lambda cfg: np.zeros((480, 640), np.uint8), "640x480"),
        (lambda cfg: np.zeros((1536, 2048, 3), np.uint8), "2-D"),
        (lambda cfg: np.zeros((1536, 2048), np.uint16), "8-bit"),
        (lambda cfg: "not an image", "2-D"),
        (
            # beyond the image's edge but for its two inner ring edges (at y = 300 mm its inner
            # three are in the image, and the pose is measured on them)
            lambda cfg: render_frame(cfg, [3000.0, 330.0, 0.0, 0, 0, 0], np.random.default_rng(0)),
            "only 2 of 7 ring edges found (need 3)",
        ),
        (
            lambda cfg: render_frame(
                cfg, [2000.0, 0.0, 0.0, 0, 0, 0], np.random.default_rng(0), Effects(occlusion=0.55)
            ),
            "",
        ),
        (  # the target behind the camera: a cluttered scene without it
            lambda cfg: render_frame(
                cfg, [5000.0, 0, 0, 0, 0, 0], np.random.default_rng(0), Effects(clutter=30)
            ),
            "target",
        ),
    ],
    ids=["empty", "wrong_size", "colour", "16bit", "not_array", "cut_off", "heavy_occlusion", "no_target"],
)
def test_invalid_images_give_invalid_results_with_reason(cfg, meter, make, reason):
    result = meter.measure(make(cfg))
    assert not result.valid
    assert result.stage == "none"
    assert result.position_mm is None and result.rpy_deg is None
    assert reason in result.reason and result.reason


def test_measured_normal_faces_the_camera(cfg, meter, images):
    r = meter.measure(images["2m_tilted"])
    assert (R_CB @ rotation_from_rpy(0.0, *r.rpy_deg[1:])[:, 0])[2] < 0


def test_lens_distortion_is_modelled(cfg):
    """With distortion in the config the pose is right; ignoring it the tilt is degrees off."""
    from gateway.config import load_config

    dcfg = load_config(overrides={"camera": {"distortion": [-0.08, 0.02, 5e-4, -3e-4, 0.0]}})
    pose = [2500.0, 150.0, -100.0, 0.0, 2.0, -1.0]  # off-axis, where distortion matters
    img = render_frame(dcfg, pose, np.random.default_rng(1), Effects())
    err = errors(PoseMeter.from_config(dcfg).measure(img), pose)
    assert err["lateral_mm"] < 0.05 and err["tilt_deg"] < 0.1, err
    naive = errors(PoseMeter.from_config(cfg).measure(img), pose)
    assert naive["tilt_deg"] > 0.3


def test_fast_lateral_motion_recovers_by_full_solve_then_prediction(cfg):
    """3.6 mm per frame at 2 m is beyond the tracker's few-pixel basin: the first jump is caught (full
    solve, `track_lost`), then constant-velocity prediction keeps the tracker on the target."""
    meter = PoseMeter.from_config(cfg)
    rng = np.random.default_rng(2)
    pose = np.array([2000.0, 0.0, 0.0, 0.0, 1.0, 1.0])
    meter.measure(render_frame(cfg, pose, rng, Effects()))
    stages = []
    for _ in range(3):
        pose = np.add(pose, [6.0, 3.0, -2.0, 0.0, 0.02, 0.0])
        r = meter.track(render_frame(cfg, pose, rng, Effects()))
        stages.append((r.stage, bool(r.details.get("track_lost"))))
        err = errors(r, pose)  # never a wrong pose reported as valid
        assert err["lateral_mm"] < 0.05 and err["tilt_deg"] < 0.15, err
    assert stages[0] == ("lowrank", True)
    assert stages[1:] == [("track", False), ("track", False)]


def test_near_range_measures_the_inner_rings_that_are_in_the_image(cfg):
    """At 0.5 m the shipped target's outer rings (135, 165 mm) leave the image: stages 1 and 2 run
    on the largest inner target whose rings are all in it, full solve and tracking alike."""
    assert cfg.target.ring_edges_mm == [15.0, 30.0, 45.0, 75.0, 105.0, 135.0, 165.0]
    meter = PoseMeter.from_config(cfg)
    rng = np.random.default_rng(3)
    pose = [3500.0, 10.0, -5.0, 0.0, 1.5, -1.0]
    r = meter.measure(render_frame(cfg, pose, rng, Effects(noise=2.0, blur=1.0)))
    err = errors(r, pose)
    assert r.details["target_edges"] == 5, r.details
    assert err["lateral_mm"] < 0.01 and err["depth_mm"] < 0.02 and err["tilt_deg"] < 0.01, err
    pose = np.add(pose, [1.0, 0.05, 0.0, 0.0, 0.01, 0.0])
    t = meter.track(render_frame(cfg, pose, rng, Effects(noise=2.0, blur=1.0)))
    assert t.stage == "track" and t.details["target_edges"] == 5, t.details
    err = errors(t, pose)
    assert err["lateral_mm"] < 0.01 and err["tilt_deg"] < 0.01, err
