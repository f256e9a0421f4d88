"""The simulated camera: the ring target rendered at a known pose in frame B, with sensor effects.

It stands in for the real camera and is the ground truth of the tests and the benchmark. Pixels are
ray-cast onto the target plane (exact perspective, optional lens distortion); pixels that straddle a
ring edge are supersampled (S x S rays) so edges are anti-aliased at the sub-pixel level. Then, in
the order light takes: background clutter (the scene, occluded by the plate), a partial occluder in
front, an illumination gradient, optical blur (Gaussian), the pixels' integration of the blurred
light (all of these on a grid finer than the pixels: Effects.oversample), sensor noise (Gaussian,
grey levels) and 8-bit quantization.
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
    of 8 x 8 rays still biased the far-range tilt by ~0.05 deg at 3 m); oversample: the optics are
    rendered and blurred on a grid this many times finer than the pixels, which then average it.

    Light is blurred before a pixel integrates it. Blurring the integrated pixels instead samples a
    narrow Gaussian once per pixel: the edges then move with their sub-pixel phase, which with a
    blur of 0.7-1 px biased the tilt at 2 m by 1.5-2.5x the noise's own error (0.005-0.008 deg, a
    target 3 mm off the principal point). On a grid twice as fine the edge pixels are within
    0.06-0.11 grey RMS of a grid 6x as fine (blur 1-0.7 px), against 0.24-0.64 grey when blurred on
    the pixels."""

    noise: float = 2.0
    blur: float = 1.0
    gradient: float = 0.0
    occlusion: float = 0.0
    clutter: int = 0
    supersample: int = 16
    oversample: int = 2


def plane_of(pose_B: Sequence[float], cam: Camera) -> PlanePose:
    """Target plane in the camera frame for a pose [x, y, z, roll, pitch, yaw] in frame B."""
    p = np.asarray(pose_B, float)
    if p.shape != (6,) or not np.all(np.isfinite(p)):
        raise ValueError(f"pose must be 6 finite numbers x y z roll pitch yaw, got {pose_B!r}")
    return pose_to_plane(p[:3], rotation_from_rpy(*p[3:]), cam)


def target_radius(plane: PlanePose, cam: Camera, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Radius on the target (mm) where the ray through each pixel (u, v) meets the plane; inf for
    rays missing it. u and v broadcast: a row of columns and a column of rows give the whole grid at
    the cost of a few image-sized operations (no lens distortion: the rays are separable)."""
    if cam.distortion is None:
        x, y = (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy
    else:
        u, v = np.broadcast_arrays(u, v)
        uv = cam.undistort_pixels(np.stack([u.ravel(), v.ravel()], axis=-1))
        x = ((uv[:, 0] - cam.cx) / cam.fx).reshape(u.shape)
        y = ((uv[:, 1] - cam.cy) / cam.fy).reshape(u.shape)
    # the ray (x, y, 1) meets the plane at t (x, y, 1) with t = X0.n / (ray.n); its in-plane offset
    # from the centre along e1 and e2 is t (ray.e) - X0.e
    n, e1, e2, X0 = plane.n, plane.e1, plane.e2, plane.X0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (X0 @ n) / (n[0] * x + n[1] * y + n[2])
        a = t * (e1[0] * x + e1[1] * y + e1[2]) - X0 @ e1
        b = t * (e2[0] * x + e2[1] * y + e2[2]) - X0 @ e2
        rho = np.hypot(a, b)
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
    u, v = np.arange(w, dtype=np.float32)[None, :], np.arange(h, dtype=np.float32)[:, None]
    signed = (u - np.float32(centre[0])) * np.float32(d[0]) + (v - np.float32(centre[1])) * np.float32(d[1])
    cover = np.clip(signed + np.float32(0.5 - x * radius), 0.0, 1.0)
    img += (np.float32(OCCLUDER_GREY) - img) * cover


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
    k = max(int(fx.oversample), 1)
    img = _optics(pose_B, rng, fx, cam.scaled(k) if k > 1 else cam, tgt, k)
    if k > 1:  # each pixel integrates its k x k cells of the blurred light
        img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)  # k x k means
    if fx.noise > 0:
        img += rng.normal(0.0, fx.noise, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8) if quantize else img


def _optics(pose_B, rng, fx: Effects, cam: Camera, tgt: RingTarget, k: int) -> np.ndarray:
    """The light on the sensor, blurred, on `cam`'s grid (k times finer than the pixels)."""
    plane = plane_of(pose_B, cam)
    img = np.full((cam.height, cam.width), SCENE_GREY, np.float32)
    _draw_clutter(img, fx.clutter, rng)
    box = plate_bbox(plane, tgt, cam, margin=2.0)
    if box is not None:
        _paint_target(img, plane, tgt, cam, box, max(-(-fx.supersample // k), 1))
    if fx.occlusion > 0:
        c = cam.project(plane.X0)
        r = tgt.plate_mm * cam.fx / max(plane.X0[2], 1.0)
        _occlude(img, c, r, min(fx.occlusion, 1.0), rng)
    if fx.gradient:
        a = rng.uniform(0, 2 * np.pi)
        scale = fx.gradient / (0.5 * cam.width)  # relative change per pixel along the direction a
        gu = (1.0 + scale * (np.arange(cam.width) - cam.cx) * np.cos(a)).astype(np.float32)[None, :]
        gv = (scale * (np.arange(cam.height) - cam.cy) * np.sin(a)).astype(np.float32)[:, None]
        img *= gu + gv
    if fx.blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), fx.blur * k)
    return img


def _paint_target(img, plane: PlanePose, tgt: RingTarget, cam: Camera, box, S: int) -> None:
    """Composite the plate over the scene in `box`, supersampling the pixels that straddle an edge."""
    u0, v0, u1, v1 = box
    u = np.arange(u0, u1, dtype=np.float64)[None, :]
    v = np.arange(v0, v1, dtype=np.float64)[:, None]
    rho = target_radius(plane, cam, u, v)
    scene = img[v0:v1, u0:u1]
    value = tgt.intensity(rho)
    out = np.where(np.isnan(value), scene, value)
    # mm of radius per pixel: a pixel whose centre lies within ~1 px of an edge may straddle it,
    # that is, an edge lies between rho - step and rho + step.
    gy, gx = np.gradient(np.where(np.isfinite(rho), rho, 0.0))
    step = np.hypot(gx, gy) + 1e-9
    edges = np.append(tgt.edges, tgt.plate_mm)
    near = np.searchsorted(edges, rho - step) != np.searchsorted(edges, rho + step)
    iy, ix = np.nonzero(near)
    if iy.size:
        off = (np.arange(S) + 0.5) / S - 0.5
        su = (u0 + ix)[:, None, None] + off[None, None, :]
        sv = (v0 + iy)[:, None, None] + off[None, :, None]
        srho = target_radius(plane, cam, su, sv)
        sval = tgt.intensity(srho)
        sval = np.where(np.isnan(sval), scene[iy, ix][:, None, None], sval)
        out[iy, ix] = sval.mean(axis=(1, 2))
    img[v0:v1, u0:u1] = out
