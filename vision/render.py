"""The simulated camera: the ring target rendered at a known pose in frame B, with sensor effects.

It stands in for the real camera and is the ground truth of the tests and the benchmark. Pixels are
ray-cast onto the target plane (exact perspective, optional lens distortion); pixels that straddle a
ring edge are supersampled (S x S rays) so edges are anti-aliased at the sub-pixel level. Then, in
the order light takes: background clutter (the scene, occluded by the plate), a partial occluder in
front, an illumination gradient, optical blur (Gaussian), sensor noise (Gaussian, grey levels) and
8-bit quantization.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import brentq

from gateway.config import CellConfig

from .camera import Camera, PlanePose, pose_to_plane, rotation_from_rpy
from .target import RingTarget

SCENE_GREY = 110.0
OCCLUDER_GREY = 60.0


@dataclass(frozen=True)
class Effects:
    """Sensor and scene effects. noise: sigma, grey levels; blur: Gaussian sigma, px; gradient:
    relative illumination change from the image centre to its edge; occlusion: fraction of the plate
    covered by an occluder (a straight-edged object entering from a random side); clutter: number of
    random background shapes; supersample: rays per pixel side on edge pixels (16: the coverage error
    of 8 x 8 rays still biased the far-range tilt by ~0.05 deg at 3 m)."""

    noise: float = 2.0
    blur: float = 1.0
    gradient: float = 0.0
    occlusion: float = 0.0
    clutter: int = 0
    supersample: int = 16


def plane_of(pose_B: Sequence[float], cam: Camera) -> PlanePose:
    """Target plane in the camera frame for a pose [x, y, z, roll, pitch, yaw] in frame B."""
    p = np.asarray(pose_B, float)
    if p.shape != (6,) or not np.all(np.isfinite(p)):
        raise ValueError(f"pose must be 6 finite numbers x y z roll pitch yaw, got {pose_B!r}")
    return pose_to_plane(p[:3], rotation_from_rpy(*p[3:]), cam)


def _rays(cam: Camera, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Camera-frame ray directions (z = 1) through pixel coordinates u, v."""
    uv = np.stack([u.ravel(), v.ravel()], axis=-1)
    uv = cam.undistort_pixels(uv)
    x = (uv[:, 0] - cam.cx) / cam.fx
    y = (uv[:, 1] - cam.cy) / cam.fy
    return np.stack([x, y, np.ones_like(x)], axis=-1).reshape(*u.shape, 3)


def _radius(plane: PlanePose, rays: np.ndarray) -> np.ndarray:
    """Radius on the target (mm) where each ray meets the plane; inf for rays missing it."""
    denom = rays @ plane.n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (plane.X0 @ plane.n) / denom
        d = t[..., None] * rays - plane.X0
        rho = np.hypot(d @ plane.e1, d @ plane.e2)
    return np.where((t > 0) & np.isfinite(rho), rho, np.inf)


def plate_bbox(plane: PlanePose, target: RingTarget, cam: Camera, margin: float) -> tuple[int, ...] | None:
    """Pixel box (u0, v0, u1, v1) that holds the plate's image plus a margin, clipped; None if off-image."""
    phi = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    P = plane.points(np.full_like(phi, target.plate_mm), phi)
    if np.any(P[:, 2] <= 1.0):
        return None
    uv = cam.project(P)
    u0 = max(int(np.floor(uv[:, 0].min() - margin)), 0)
    v0 = max(int(np.floor(uv[:, 1].min() - margin)), 0)
    u1 = min(int(np.ceil(uv[:, 0].max() + margin)) + 1, cam.width)
    v1 = min(int(np.ceil(uv[:, 1].max() + margin)) + 1, cam.height)
    return (u0, v0, u1, v1) if u1 > u0 and v1 > v0 else None


def _draw_clutter(img: np.ndarray, n: int, rng: np.random.Generator) -> None:
    h, w = img.shape
    for _ in range(n):
        grey = float(rng.uniform(30, 230))
        kind = rng.integers(3)
        p = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        if kind == 0:
            q = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
            cv2.line(img, p, q, grey, int(rng.integers(1, 12)), cv2.LINE_AA)
        elif kind == 1:
            q = (p[0] + int(rng.uniform(20, w / 4)), p[1] + int(rng.uniform(20, h / 4)))
            cv2.rectangle(img, p, q, grey, -1, cv2.LINE_AA)
        else:
            cv2.circle(img, p, int(rng.uniform(5, h / 6)), grey, int(rng.choice([-1, 3])), cv2.LINE_AA)


def _occlude(img: np.ndarray, centre: np.ndarray, radius: float, fraction: float, rng: np.random.Generator):
    """Cover `fraction` of the disc (centre, radius px) by a straight-edged occluder (anti-aliased)."""
    # Segment of a disc beyond a chord at x = h / R covers (acos x - x sqrt(1 - x^2)) / pi of it.
    x = brentq(lambda x: (np.arccos(x) - x * np.sqrt(1 - x * x)) / np.pi - fraction, -1.0, 1.0)
    a = rng.uniform(0, 2 * np.pi)
    d = np.array([np.cos(a), np.sin(a)])
    h, w = img.shape
    v, u = np.mgrid[0:h, 0:w]
    signed = (u - centre[0]) * d[0] + (v - centre[1]) * d[1] - x * radius
    cover = np.clip(0.5 + signed, 0.0, 1.0)
    img[:] = img * (1 - cover) + OCCLUDER_GREY * cover


def render_frame(
    cfg: CellConfig | None,
    pose_B: Sequence[float],
    rng: np.random.Generator | None = None,
    effects: Effects | None = None,
    camera: Camera | None = None,
    target: RingTarget | None = None,
    quantize: bool = True,
) -> np.ndarray:
    """Grayscale uint8 image (height, width) of the target at pose [x, y, z, roll, pitch, yaw] in B.

    `camera`/`target` override the config's (e.g. a lower-resolution camera for a thumbnail).
    quantize=False returns the float32 irradiance before 8-bit rounding (for noise-free models).
    """
    cam = camera or Camera.from_config(cfg)
    tgt = target or RingTarget.from_config(cfg)
    fx = effects or Effects()
    rng = rng or np.random.default_rng(0)
    plane = plane_of(pose_B, cam)

    img = np.full((cam.height, cam.width), SCENE_GREY, np.float32)
    _draw_clutter(img, fx.clutter, rng)
    box = plate_bbox(plane, tgt, cam, margin=2.0)
    if box is not None:
        _paint_target(img, plane, tgt, cam, box, fx.supersample)
    if fx.occlusion > 0:
        c = cam.project(plane.X0)
        r = tgt.plate_mm * cam.fx / max(plane.X0[2], 1.0)
        _occlude(img, c, r, min(fx.occlusion, 1.0), rng)
    if fx.gradient:
        a = rng.uniform(0, 2 * np.pi)
        v, u = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float32)
        g = ((u - cam.cx) * np.cos(a) + (v - cam.cy) * np.sin(a)) / (0.5 * cam.width)
        img *= 1.0 + np.float32(fx.gradient) * g
    if fx.blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), fx.blur)
    if fx.noise > 0:
        img += rng.normal(0.0, fx.noise, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8) if quantize else img


def _paint_target(img, plane: PlanePose, tgt: RingTarget, cam: Camera, box, S: int) -> None:
    """Composite the plate over the scene in `box`, supersampling the pixels that straddle an edge."""
    u0, v0, u1, v1 = box
    v, u = np.mgrid[v0:v1, u0:u1].astype(np.float64)
    rho = _radius(plane, _rays(cam, u, v))
    scene = img[v0:v1, u0:u1]
    value = tgt.intensity(rho)
    out = np.where(np.isnan(value), scene, value)
    # mm of radius per pixel: a pixel whose centre lies within ~1 px of an edge may straddle it.
    gy, gx = np.gradient(np.where(np.isfinite(rho), rho, 0.0))
    step = np.hypot(gx, gy) + 1e-9
    edges = np.append(tgt.edges, tgt.plate_mm)
    near = np.min(np.abs(rho[..., None] - edges), axis=-1) < 1.0 * step
    iy, ix = np.nonzero(near)
    if iy.size:
        off = (np.arange(S) + 0.5) / S - 0.5
        su = u[iy, ix][:, None, None] + off[None, None, :]
        sv = v[iy, ix][:, None, None] + off[None, :, None]
        su, sv = np.broadcast_arrays(su, sv)
        srho = _radius(plane, _rays(cam, su, sv))
        sval = tgt.intensity(srho)
        sval = np.where(np.isnan(sval), scene[iy, ix][:, None, None], sval)
        out[iy, ix] = sval.mean(axis=(1, 2))
    img[v0:v1, u0:u1] = out
