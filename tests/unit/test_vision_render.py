"""The simulated camera's optics: light blurred before the pixels integrate it."""

from __future__ import annotations

import numpy as np
import pytest

from vision.camera import Camera
from vision.render import Effects, render_frame
from vision.target import RingTarget


@pytest.fixture(scope="module")
def crop(cfg):
    """The shipped camera's pinhole at 2 m, cropped around the target, the centre half a pixel off
    the grid (the shipped principal point's phase)."""
    cam, target = Camera.from_config(cfg), RingTarget.from_config(cfg)
    half = int(1.1 * target.plate_mm * cam.fx / 2000.0)
    return Camera(cam.fx, cam.fy, half + 0.5, half + 0.5, 2 * half + 2, 2 * half + 2, cam.distance_mm)


def test_the_image_converges_as_the_optics_grid_gets_finer(cfg, crop):
    pose = [crop.distance_mm - 2000.0, 3.0, -2.0, 0.0, 1.06, 1.06]

    def render(oversample: int) -> np.ndarray:
        fx = Effects(noise=0.0, blur=0.7, supersample=16, oversample=oversample)
        return render_frame(cfg, pose, None, fx, camera=crop, quantize=False)

    finest = render(6)
    edges = np.abs(finest - 120.0) < 95.0  # the pixels between black and white
    rms = {k: float(np.sqrt(np.mean((render(k) - finest)[edges] ** 2))) for k in (1, 2)}
    # The shipped default (2) is close to the limit; blurring the integrated pixels (1) is not.
    assert rms[2] < 0.15, rms
    assert rms[1] > 3 * rms[2], rms


def test_oversampling_keeps_the_image_size_and_its_mean_light(cfg, crop):
    pose = [crop.distance_mm - 2000.0, 0.0, 0.0, 0.0, 0.5, -0.5]
    fx = [Effects(noise=0.0, oversample=k) for k in (1, 3)]
    images = [render_frame(cfg, pose, None, f, camera=crop, quantize=False) for f in fx]
    assert images[0].shape == images[1].shape == (crop.height, crop.width)
    assert abs(float(images[0].mean()) - float(images[1].mean())) < 0.05
