"""Final stage of every pose: a model-based fit of the rendered target to the image pixels.

Edge fitting (stage 1) and the unfolded low-rank profile (stage 2) sample the image through
interpolation and per-row normalization; neither reaches the noise floor at 2-4 m, where a ring
edge is a few pixels of arc. Here the pose is fitted to the pixels themselves, by Gauss-Newton on

    I(u, v) = a_z + a'_z t + (b_z + b'_z t) P(rho(u, v; pose))

where rho is the target radius the pixel's ray meets (exact perspective and lens distortion),
P(rho) = sum_k s_k Phi((rho - r_k) / sigma_mm + sigma_mm / (2 r_k)) the ring profile blurred by a
Gaussian of sigma (px, fitted: defocus is not known) with the inward shift blur gives a curved
edge, and (a, a', b, b') a local offset and gain, with a tangential slope t, in each zone (one ring
edge x one angular sector): uneven light, vignetting and a dirty plate change them slowly. The
linear terms are eliminated per zone (variable projection), so only the pose and the blur are
iterated. Pixels beyond the outer ring (the plate's rim and the scene) are not used; zones whose
fit is poor or whose contrast is gone (occluded) are set aside, and so are single pixels beyond
3.5 sigma of the residual.

Parameters (those of `lowrank.perturbed`, plus depth): tilt about e1, e2 (rad), the centre's image
shift (px, at constant depth) and ln(depth). Their covariance is the Gauss-Newton one,
sigma^2 (J^T J)^-1 with the nuisance terms projected out and sigma the residual RMS of the inliers
(the image noise when the model is right; larger when it is not, so the uncertainty grows with
model error), at the fitted pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from .camera import Camera, PlanePose, plane_to_pose_B
from .lowrank import perturbed
from .target import RingTarget

SECTORS = 16
BAND_SIGMAS = 3.0  # the band around each edge reaches this many blur sigmas (plus BAND_EXTRA_PX)
BAND_EXTRA_PX = 1.5
REJECT_SIGMAS = 3.5
SATURATED_SIGMAS = 8.5  # ndtr(8.5) is 1 - 1e-17: an edge this far from a pixel is a step there
MAX_PIXELS = 200000  # bounds the time on larger sensors; the shipped camera never reaches it
EDGE_ERROR_PX = 0.0015  # independent edge-position error per zone (print, lens, edge model), px
CONVERGED_SIGMAS = 0.2  # a step this many sigmas or less ends the iterations
ZONE_OUTLIER_SHARE = 0.02  # noise alone puts 0.05 % of pixels beyond 3.5 sigma
_EPS = np.array([2e-5, 2e-5, 2e-3, 2e-3, 2e-6])
POSE_PARAMS = 5


@dataclass
class PixelFit:
    plane: PlanePose
    cov: np.ndarray  # (5, 5) covariance of the parameters (see the module docstring)
    noise: float  # residual RMS of the inlier pixels, grey levels
    blur_px: float  # fitted blur sigma (pixel area included), px
    outliers: float  # share of candidate pixels set aside (zones and single pixels)
    iterations: int
    converged: bool
    pixels: int  # inlier pixels

    def pose_sigma(self, cam: Camera) -> tuple[list[float], list[float | None]]:
        """1-sigma of the pose in frame B: position (mm) and [None, pitch, yaw] (deg)."""
        cov = pose_covariance(self.plane, self.cov, cam)
        s = np.sqrt(np.maximum(np.diag(cov), 0.0))
        return [float(v) for v in s[:3]], [None, float(s[3]), float(s[4])]


def apply(plane: PlanePose, p: np.ndarray, cam: Camera) -> PlanePose:
    """The plane moved by parameters p (tilt e1, tilt e2 rad, du, dv px, ln depth)."""
    q = perturbed(plane, p[:4], cam)
    return PlanePose(q.X0 * np.exp(p[4]), q.n, q.e1, q.e2)


def pose_vector(plane: PlanePose, cam: Camera) -> np.ndarray:
    position, pitch, yaw = plane_to_pose_B(plane, cam)
    return np.array([*position, pitch, yaw])


def pose_covariance(plane: PlanePose, cov: np.ndarray, cam: Camera) -> np.ndarray:
    """Parameter covariance -> covariance of (x, y, z mm, pitch, yaw deg) in frame B."""
    base = pose_vector(plane, cam)
    g = np.empty((5, POSE_PARAMS))
    for i in range(POSE_PARAMS):
        dp = np.zeros(POSE_PARAMS)
        dp[i] = _EPS[i]
        g[:, i] = (pose_vector(apply(plane, dp, cam), cam) - base) / _EPS[i]
    return g @ cov @ g.T


class _Pixels:
    """The candidate pixels around the ring edges for a pose: their rays, zones and tangent coordinate."""

    def __init__(self, img_shape, plane: PlanePose, target: RingTarget, cam: Camera, blur_px: float):
        px_per_mm = cam.fx / plane.X0[2]
        half = (BAND_SIGMAS * blur_px + BAND_EXTRA_PX) / px_per_mm  # mm
        edges = target.edges
        gaps = np.diff(np.concatenate([[0.0], edges]))
        uv = []
        for r, gap in zip(edges, gaps, strict=True):
            lo = max(r - half, r - 0.5 * gap)
            rho = np.arange(lo, r + half, 0.4 / px_per_mm)
            n_phi = int(np.ceil(2 * np.pi * (r + half) * px_per_mm / 0.4))
            phi = np.linspace(0, 2 * np.pi, n_phi, endpoint=False)
            R, PHI = np.meshgrid(rho, phi)
            uv.append(cam.project(plane.points(R, PHI)).reshape(-1, 2))
        uv = np.rint(np.concatenate(uv)).astype(np.int64)
        h, w = img_shape
        uv = uv[(uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)]
        key = _distinct_pixels(uv, w)
        if key.size > MAX_PIXELS:  # near range: a regular subset keeps the time bounded
            key = key[:: int(np.ceil(key.size / MAX_PIXELS))]
        self.v, self.u = np.divmod(key, w)
        self.index = key
        pts = np.stack([self.u, self.v], axis=-1).astype(float)
        pts = cam.undistort_pixels(pts)
        self.rays = np.stack(
            [(pts[:, 0] - cam.cx) / cam.fx, (pts[:, 1] - cam.cy) / cam.fy, np.ones(len(pts))], axis=-1
        )
        self.target = target
        self.max_rho = edges[-1] + half

    def polar(self, planes: list[PlanePose]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Target radius (mm) and angle (rad) where each pixel's ray meets the first plane, and the
        radius alone (N, k) on the k others (the finite differences need no angle): one matrix
        product for all of them."""
        axes = np.array([[p.n, p.e1, p.e2] for p in planes])  # (k + 1, 3 axes, 3)
        centre = np.einsum("pj,paj->pa", np.array([p.X0 for p in planes]), axes)  # X0 on each axis
        along = (self.rays @ axes.reshape(-1, 3).T).reshape(len(self.rays), len(planes), 3)
        # the ray meets a plane at t ray, t = X0.n / ray.n; its offset from the centre along e1, e2
        t = centre[:, 0] / along[..., 0]
        a = t * along[..., 1] - centre[:, 1]
        b = t * along[..., 2] - centre[:, 2]
        return np.hypot(a[:, 0], b[:, 0]), np.arctan2(b[:, 0], a[:, 0]), np.hypot(a[:, 1:], b[:, 1:])


def _distinct_pixels(uv: np.ndarray, width: int) -> np.ndarray:
    """Sorted distinct flat indices v * width + u of pixels (N, 2), from a mask over their bounding
    box rather than np.unique of the band's samples (at 0.4 px spacing each pixel is hit about six
    times)."""
    if not len(uv):
        return np.zeros(0, np.int64)
    lo = uv.min(axis=0)
    span = uv.max(axis=0) - lo + 1
    mask = np.zeros(int(span[1]) * int(span[0]), bool)
    mask[(uv[:, 1] - lo[1]) * span[0] + (uv[:, 0] - lo[0])] = True
    dv, du = np.divmod(np.flatnonzero(mask), span[0])
    return (dv + lo[1]) * width + (du + lo[0])


def _profile(rho: np.ndarray, nearest: np.ndarray, edges: np.ndarray, sigma_mm: float, use: np.ndarray):
    """Blurred ring profile P(rho) (0 black .. 1 white), dP/drho (1/mm) and dP/d ln(sigma).

    Each pixel is evaluated on its nearest edge and as many neighbours as it takes for every edge
    left out to be SATURATED_SIGMAS away from every pixel in use: there an edge's blurred step is
    0 or 1 to double precision, so the edges below the window add their signs and the ones above
    nothing. Pixels not in use get the same formula (finite values; the fit gives them no weight)."""
    sign = np.where(np.arange(edges.size) % 2 == 0, 1.0, -1.0)
    offset = rho - edges[nearest]
    reach = SATURATED_SIGMAS * sigma_mm + float(np.max(np.abs(offset[use]), initial=0.0))
    gap = float(np.min(np.diff(edges), initial=np.inf))
    m = min(max(int(np.ceil(reach / gap)) - 1, 0), edges.size - 1)
    k = nearest[:, None] + np.arange(-m, m + 1)
    kc = np.clip(k, 0, edges.size - 1)
    s = np.where(k == kc, sign[kc], 0.0)  # 0 for the window's places beyond the first or last edge
    r = edges[kc]
    x = (rho[:, None] - r) / sigma_mm + sigma_mm / (2 * r)
    pdf = np.exp(-0.5 * x * x) / np.sqrt(2 * np.pi)
    dx_dls = -(rho[:, None] - r) / sigma_mm + sigma_mm / (2 * r)
    below = np.concatenate([[0.0], np.cumsum(sign)])[np.clip(nearest - m, 0, edges.size)]
    return below + (s * ndtr(x)).sum(axis=1), (s * pdf).sum(axis=1) / sigma_mm, (s * pdf * dx_dls).sum(axis=1)


def _zone_fit(zone, n_zones, w, basis, columns):
    """Weighted least squares per zone of `columns` (N, c) on `basis` (N, 4); fitted values (N, c)."""
    nb = basis.shape[1]
    wb = basis * w[:, None]
    gram = np.zeros((n_zones, nb, nb))
    for i in range(nb):
        for j in range(i, nb):
            gram[:, i, j] = gram[:, j, i] = np.bincount(zone, wb[:, i] * basis[:, j], n_zones)
    rhs = np.stack(
        [np.stack([np.bincount(zone, wb[:, i] * c, n_zones) for i in range(nb)], -1) for c in columns.T], -1
    )
    gram += np.eye(nb) * 1e-9 * (np.trace(gram, axis1=1, axis2=2)[:, None, None] + 1.0)
    coef = np.linalg.solve(gram, rhs)  # (zones, nb, c)
    return np.einsum("nb,nbc->nc", basis, coef[zone]), coef


def fit_pixels(
    img: np.ndarray,
    plane: PlanePose,
    target: RingTarget,
    cam: Camera,
    blur_px: float = 1.0,
    iterations: int = 4,
) -> PixelFit:
    """Refine `plane` on the pixels (iterations=0: only the covariance at `plane`)."""
    sigma_px = float(np.hypot(blur_px, np.sqrt(1.0 / 12.0)))  # the pixel's area widens the edge
    pix = _Pixels(img.shape, plane, target, cam, sigma_px)
    data = img.reshape(-1)[pix.index].astype(float)
    edges = target.edges
    converged = False
    it = 0  # iterations done
    cov = np.full((POSE_PARAMS, POSE_PARAMS), np.nan)
    noise, keep_share, inliers = np.nan, 0.0, 0
    update = iterations > 0
    for step_count in range(1, max(iterations, 1) + 1):
        it = step_count
        px_per_mm = cam.fx / plane.X0[2]
        sigma_mm = sigma_px / px_per_mm
        rho, phi, moved = pix.polar([plane, *(apply(plane, step, cam) for step in np.diag(_EPS))])
        use = rho < pix.max_rho
        nearest = np.searchsorted(0.5 * (edges[1:] + edges[:-1]), rho)  # argmin |rho - edge|, ties low
        sector = np.floor((phi + np.pi) / (2 * np.pi) * SECTORS).astype(int) % SECTORS
        zone = nearest * SECTORS + sector
        n_zones = edges.size * SECTORS
        t = ((phi + np.pi) / (2 * np.pi) * SECTORS) % 1.0 - 0.5
        p, dp_drho, dp_dls = _profile(rho, nearest, edges, sigma_mm, use)
        dp = np.empty((rho.size, POSE_PARAMS + 1))
        dp[:, :-1] = dp_drho[:, None] * (moved - rho[:, None]) / _EPS
        dp[:, -1] = dp_dls
        basis = np.stack([np.ones_like(t), t, p, t * p], axis=-1)
        w = use.astype(float)
        for _ in range(2):  # zones, then single pixels, that do not fit
            fitted, coef = _zone_fit(zone, n_zones, w, basis, data[:, None])
            r = data - fitted[:, 0]
            w, noise = _weights(r, w, zone, n_zones, coef[:, 2, 0], use)
        gain = coef[zone, 2, 0] + coef[zone, 3, 0] * t
        jac = dp * gain[:, None]
        jac = jac - _zone_fit(zone, n_zones, w, basis, jac)[0]
        jw = jac * w[:, None]
        normal = jw.T @ jac
        inliers = int(w.sum())
        dof = max(inliers - 4 * len(np.unique(zone[w > 0])) - POSE_PARAMS - 1, 1)
        noise = float(np.sqrt(np.sum(w * r * r) / dof))
        try:
            bread = np.linalg.inv(normal)
        except np.linalg.LinAlgError:
            break
        # An edge displaced by EDGE_ERROR_PX in one zone changes the pixels by gain * dP/drho * shift.
        shift = jw * (gain * dp_drho * EDGE_ERROR_PX / px_per_mm)[:, None]
        cov = _covariance(bread, noise, jw * r[:, None], shift, zone, n_zones)[:POSE_PARAMS, :POSE_PARAMS]
        keep_share = inliers / max(int(use.sum()), 1)
        if not update:
            break
        delta = np.linalg.solve(normal, jw.T @ r)
        plane = apply(plane, delta[:POSE_PARAMS], cam)
        sigma_px = float(np.clip(sigma_px * np.exp(delta[-1]), 0.3, 6.0))
        # Converged when the step is well inside its own uncertainty: the step after one of 0.2 sigma
        # was 0.0-0.1 sigma on tracked frames at 1-4 m, a variance of 1 % at most.
        if np.all(np.abs(delta[:POSE_PARAMS]) < CONVERGED_SIGMAS * np.sqrt(np.diag(cov))):
            converged = True
            break
    return PixelFit(
        plane, cov, noise, sigma_px, 1.0 - keep_share, it if update else 0, converged or not update, inliers
    )


def _covariance(bread, noise, scores, shift, zone, n_zones) -> np.ndarray:
    """Parameter covariance: the larger of the Gauss-Newton one noise^2 (J^T J)^-1 and the
    zone-clustered sandwich (J^T J)^-1 (sum_z g_z g_z^T) (J^T J)^-1 with g_z = J_z^T r_z (residuals
    that follow a zone's Jacobian: unmodelled light or blur shape), plus the effect of an
    independent edge error of EDGE_ERROR_PX in every zone (print, lens and edge-model error that
    no residual shows)."""

    def per_zone(columns):
        return np.stack([np.bincount(zone, c, n_zones) for c in columns.T], axis=-1)

    g = per_zone(scores)
    n, p = int(np.any(g != 0, axis=1).sum()), scores.shape[1]
    sandwich = bread @ (g.T @ g) @ bread * n / max(n - p, 1)
    gn = noise**2 * bread
    e = per_zone(shift)
    model = bread @ (e.T @ e) @ bread
    return model + (sandwich if np.trace(sandwich[:2, :2]) > np.trace(gn[:2, :2]) else gn)


def _weights(r, w, zone, n_zones, contrast, use):
    """0/1 weights: zones with little contrast or a poor fit, then pixels beyond REJECT_SIGMAS."""
    live = use & (w > 0)
    count = np.bincount(zone, live, n_zones)
    ms = np.bincount(zone, live * r * r, n_zones) / np.maximum(count, 1)
    populated = count > 8
    if not populated.any():
        return np.zeros_like(w), np.nan
    typical_rms = np.sqrt(np.median(ms[populated]))
    typical_contrast = np.median(np.abs(contrast[populated]))
    good = populated & (np.sqrt(ms) < 3.0 * typical_rms) & (np.abs(contrast) > 0.5 * typical_contrast)
    w = use & good[zone]
    noise = 1.4826 * np.median(np.abs(r[w])) if w.any() else np.nan
    ok = w & (np.abs(r) < REJECT_SIGMAS * noise)
    # A zone with more than a few outliers holds a foreign edge (an occluder's, a shadow's): its
    # other pixels are biased by the edge's blurred tail, so the whole zone goes.
    bad_share = np.bincount(zone, w & ~ok, n_zones) / np.maximum(np.bincount(zone, w, n_zones), 1)
    ok &= (bad_share < ZONE_OUTLIER_SHARE)[zone]
    return ok.astype(float), noise
