"""The pose's 1-sigma uncertainty: in the message (optional, validated) and honest on rendered images."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.messaging import MessageError, decode, encode
from gateway.messaging.vision import VisionPose
from vision.measure import PoseMeter
from vision.render import Effects, render_frame

POSE = {"stamp": 1.0, "seq": 0, "position_mm": [2000.0, 1.0, 2.0], "rpy_deg": [None, 0.1, 0.2], "valid": True}
SIGMA = {"position_mm": [0.02, 0.001, 0.001], "rpy_deg": [None, 0.01, 0.012]}


def test_pose_without_sigma_stays_valid():
    msg = decode(VisionPose, encode(VisionPose(stage="lowrank", **POSE)))
    assert msg.sigma is None


def test_sigma_round_trips_with_the_lead_s_names():
    msg = decode(VisionPose, encode(VisionPose(stage="track", sigma=SIGMA, **POSE)))
    assert msg.sigma.position_mm == SIGMA["position_mm"] and msg.sigma.rpy_deg[1:] == SIGMA["rpy_deg"][1:]
    assert msg.sigma.rpy_deg[0] is None


@pytest.mark.parametrize(
    "sigma",
    [
        {"position_mm": [0.02, -0.001, 0.001], "rpy_deg": [None, 0.01, 0.01]},
        {"position_mm": [0.02, 0.0, 0.001], "rpy_deg": [None, 0.01, 0.01]},
        {"position_mm": [0.02, 0.001, 0.001], "rpy_deg": [0.1, 0.01, 0.01]},
        {"position_mm": [0.02, 0.001, 0.001], "rpy_deg": [None, None, 0.01]},
        {"position_mm": [0.02, 0.001], "rpy_deg": [None, 0.01, 0.01]},
        {"position_mm": [0.02, 0.001, 0.001], "rpy_deg": [None, 0.01, 0.01], "cov": []},
    ],
)
def test_bad_sigma_is_refused(sigma):
    import json

    raw = json.dumps({**POSE, "stage": "lowrank", "sigma": sigma}).encode()
    with pytest.raises(MessageError):
        decode(VisionPose, raw)
    nan = json.dumps({**POSE, "stage": "lowrank", "sigma": SIGMA}).replace("0.012", "NaN").encode()
    with pytest.raises(MessageError):
        decode(VisionPose, nan)


@pytest.fixture(scope="module")
def meter(cfg):
    return PoseMeter.from_config(cfg)


def _frame(cfg, meter, d, noise, seed):
    rng = np.random.default_rng(seed)
    pose = [meter.camera.distance_mm - d, 6.0, -9.0, 4.0, 1.2, -0.8]
    img = render_frame(cfg, pose, rng, Effects(noise=noise, blur=1.0, gradient=0.1, clutter=8))
    return pose, meter.measure(img)


def _z(result, pose):
    got = np.array([*result.position_mm, *result.rpy_deg[1:]])
    sigma = np.array([*result.sigma["position_mm"], *result.sigma["rpy_deg"][1:]])
    return (got - np.array([*pose[:3], *pose[4:]])) / sigma, sigma


def test_every_full_solve_and_track_carries_sigma(cfg, meter):
    pose, r = _frame(cfg, meter, 1500.0, 2.0, 0)
    assert r.valid and r.details["refined"] == "pixels"
    assert r.to_dict()["sigma"]["rpy_deg"][0] is None
    z, sigma = _z(r, pose)
    assert np.all(sigma > 0) and np.all(np.abs(z) < 5)
    nxt = list(np.add(pose, [1.0, 0.02, 0.0, 0.0, 0.01, 0.0]))
    tr = meter.track(render_frame(cfg, nxt, np.random.default_rng(1), Effects(noise=2.0, blur=1.0)))
    assert tr.stage == "track" and np.all(np.abs(_z(tr, nxt)[0]) < 5)


def test_sigma_follows_the_image_noise_and_errors(cfg, meter):
    """Sigma grows with the noise (it is measured, not configured), and the errors stay within it."""
    zs, small, large = [], [], []
    for seed in range(3):
        pose, r = _frame(cfg, meter, 1500.0, 2.0, seed)
        z, s = _z(r, pose)
        zs.append(z)
        small.append(s)
        pose, r = _frame(cfg, meter, 1500.0, 6.0, seed)
        large.append(_z(r, pose)[1])
    ratio = np.mean(large, axis=0) / np.mean(small, axis=0)
    assert np.all((ratio > 1.8) & (ratio < 4.0)), ratio
    assert 0.1 < float(np.mean(np.square(zs))) < 3.0
