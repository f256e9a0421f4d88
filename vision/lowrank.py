"""Stage 2, the paper's refinement (section 3.2, eqs. 11-12): TILT on the radially unfolded target.

The image is unfolded about the current centre under the current perspective: sample points at
polar coordinates (rho, phi) on the target plane are projected into the image, so row j of the
unfolded matrix D is the radial grey profile at angle phi_j. At the true pose every row is the same
profile (the rotational symmetry becomes a translational one) and D is low-rank; a wrong centre or
tilt shifts the edges by an amount that varies with phi and raises the rank. We solve

    min ||A||_* + lambda ||E||_1   s.t.   D(tau) + J dtau = A + E

by the inexact augmented Lagrange multiplier method, linearized in the pose parameters tau
(tilt about the two in-plane axes, centre shift in the image), and iterate the linearization
(Zhang, Ganesh, Liang, Ma, TILT, IJCV 2012). Only bands around the ring edges are sampled: the flat
bands carry no pose information, and this keeps D small (hundreds x tens) so each SVD is cheap.
E absorbs occlusion and clutter; the fraction of samples it takes is reported.

The depth (distance along the centre's ray) leaves the unfolded matrix exactly as low-rank (it only
rescales rho), so TILT cannot see it: it is read afterwards from where the edges sit in the
low-rank profile against the known ring radii.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera, PlanePose
from .ellipse import bilinear
from .target import RingTarget


@dataclass
class LowRankResult:
    plane: PlanePose
    iterations: int
    converged: bool
    step_px: float  # size of the last update (image pixels equivalent)
    rank_residual: float  # RMS of the inlier residual, in units of the ring contrast (noise level)
    sparse_fraction: float  # share of samples with errors > 1/4 of the contrast (occlusion, clutter)
    valid_fraction: float  # share of samples that fell inside the image


def perturbed(plane: PlanePose, p: np.ndarray, cam: Camera) -> PlanePose:
    """Plane after tilting by p[0], p[1] (rad) about e1, e2 and moving the centre's image by
    p[2], p[3] (px) at constant depth."""
    w = p[0] * plane.e1 + p[1] * plane.e2
    th = np.linalg.norm(w)
    if th > 0:
        k = w / th
        Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx
    else:
        R = np.eye(3)
    z = plane.X0[2]
    X0 = plane.X0 + np.array([p[2] * z / cam.fx, p[3] * z / cam.fy, 0.0])
    return PlanePose(X0, R @ plane.n, R @ plane.e1, R @ plane.e2)


# Edge band half-width (px): a blurred edge (sigma <= 1.5 px) fits; wider flats add only noise.
BAND_HALF_WIDTH_PX = 3.5


class Unfolding:
    """The polar sampling grid: bands of radii around each ring edge, at n_angles angles."""

    def __init__(self, target: RingTarget, px_per_mm: float, n_angles: int, step_px: float = 0.7):
        edges = target.edges
        gaps = np.diff(np.concatenate([[0.0], edges, [target.plate_mm]]))
        cols, band = [], []
        for k, r in enumerate(edges):
            w_px = float(np.clip(0.45 * px_per_mm * min(gaps[k], gaps[k + 1]), 1.5, BAND_HALF_WIDTH_PX))
            off = np.arange(-w_px, w_px + 1e-9, step_px) / px_per_mm
            cols.append(r + off)
            band.append(np.full(off.size, k))
        self.rho = np.concatenate(cols)
        self.band = np.concatenate(band)
        self.phi = np.linspace(0, 2 * np.pi, n_angles, endpoint=False)
        self.R, self.PHI = np.meshgrid(self.rho, self.phi)
        self.masked_fraction = 0.0  # share of samples set aside by the last normalize()

    def normalize(self, D: np.ndarray, J: np.ndarray | None = None):
        """Scale each row's segment of each band to run from 0 to 1 between its own end levels.

        Uneven light multiplies and offsets the rows differently, which adds rank the nuclear norm
        would try to remove by moving the pose (a bias); normalizing locally, as an edge detector
        does, leaves the rows of the true pose identical (rank one). A segment without the ring's
        contrast (occluded, off the plate) carries no edge: it is replaced by the band's median
        profile and given no weight (zero Jacobian)."""
        D = D.copy()
        J = None if J is None else J.copy()
        masked = 0
        for k in np.unique(self.band):
            cols = np.flatnonzero(self.band == k)
            lo = D[:, cols[:2]].mean(axis=1, keepdims=True)
            hi = D[:, cols[-2:]].mean(axis=1, keepdims=True)
            span = hi - lo
            typical = np.median(span)
            bad = (span / typical < 0.5).ravel()
            span[bad] = typical
            D[:, cols] = (D[:, cols] - lo) / span
            # A foreign edge (occluder, clutter) in the segment: not a monotone 0 -> 1 step.
            seg = D[:, cols]
            bad |= (np.min(np.diff(seg, axis=1), axis=1) < -0.3) | (np.min(seg, axis=1) < -0.3)
            bad |= np.max(seg, axis=1) > 1.3
            if bad.any() and not bad.all():
                D[np.ix_(bad, cols)] = np.median(D[np.ix_(~bad, cols)], axis=0)
            if J is not None:
                J[:, cols] /= span[..., None]
                J[np.ix_(bad, cols)] = 0.0
            masked += int(bad.sum()) * cols.size
        self.masked_fraction = masked / D.size
        return D, J

    def pixels(self, plane: PlanePose, cam: Camera) -> np.ndarray:
        return cam.project(plane.points(self.R, self.PHI))


def _sample(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    return bilinear(img, uv[..., 0], uv[..., 1])


def _svt(X: np.ndarray, tau: float) -> np.ndarray:
    """Singular value thresholding. X is tall and narrow (angles x radii), so the SVD is taken
    through the small Gram matrix X^T X: several times faster than a full SVD here."""
    w, V = np.linalg.eigh(X.T @ X)
    s = np.sqrt(np.maximum(w, 0.0))
    keep = s > tau
    if not np.any(keep):
        return np.zeros_like(X)
    Vk = V[:, keep]
    return (X @ Vk) * (1.0 - tau / s[keep]) @ Vk.T


def _shrink(X: np.ndarray, tau: float) -> np.ndarray:
    return np.sign(X) * np.maximum(np.abs(X) - tau, 0.0)


def inexact_alm(D: np.ndarray, J: np.ndarray, lam: float, max_iter: int = 60, tol: float = 1e-6):
    """One linearized TILT step: A (low-rank), E (sparse), dp with D + J dp = A + E (J: (m*n, p))."""
    m, n = D.shape
    Jpinv = np.linalg.pinv(J)
    Y = np.zeros_like(D)
    E = np.zeros_like(D)
    dp = np.zeros(J.shape[1])
    mu = 1.25 / np.linalg.norm(D, 2)
    rho = 1.8
    nD = np.linalg.norm(D)
    A = D
    for _ in range(max_iter):
        Dt = D + (J @ dp).reshape(m, n)
        A = _svt(Dt - E + Y / mu, 1.0 / mu)
        E = _shrink(Dt - A + Y / mu, lam / mu)
        dp = Jpinv @ (A + E - D - Y / mu).ravel()
        R = D + (J @ dp).reshape(m, n) - A - E
        Y += mu * R
        mu *= rho
        if np.linalg.norm(R) < tol * nD:
            break
    return A, E, dp


def _unfold(img, plane: PlanePose, target: RingTarget, cam: Camera, n_angles: int):
    """Unfolded, photometrically normalized matrix D (angles x radii), its Jacobian J (..., 4) in
    the pose parameters of `perturbed`, and the share of samples inside the image."""
    eps = np.array([1e-5, 1e-5, 1e-3, 1e-3])
    grid = Unfolding(target, cam.fx / plane.X0[2], n_angles)
    uv = grid.pixels(plane, cam)
    D = _sample(img, uv)
    dx, dy = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    gx = 0.5 * (_sample(img, uv + dx) - _sample(img, uv - dx))
    gy = 0.5 * (_sample(img, uv + dy) - _sample(img, uv - dy))
    valid = np.isfinite(D)
    if valid.mean() < 0.5:
        raise ValueError("refinement could not sample the target (off the image)")
    # d(uv)/dp varies slowly across a band: take it at each band's ring radius, chain it with
    # the image gradient at every sample.
    bands = np.unique(grid.band)
    centre = np.array([np.flatnonzero(grid.band == k)[np.count_nonzero(grid.band == k) // 2] for k in bands])
    at = np.searchsorted(bands, grid.band)
    R, PHI = grid.R[:, centre], grid.PHI[:, centre]
    base = cam.project(plane.points(R, PHI))
    J = np.empty((*D.shape, 4))
    for i in range(4):
        dp = np.zeros(4)
        dp[i] = eps[i]
        duv = ((cam.project(perturbed(plane, dp, cam).points(R, PHI)) - base) / eps[i])[:, at]
        J[..., i] = gx * duv[..., 0] + gy * duv[..., 1]
    # Samples off the image: fill with the column mean, leave them to the sparse term.
    colmean = np.nanmean(np.where(valid, D, np.nan), axis=0)
    D = np.where(valid, D, colmean[None, :])
    J = np.where(valid[..., None], np.nan_to_num(J), 0.0)
    D, J = grid.normalize(D, J)
    return D, J, float(valid.mean()), grid


def _param_scale(target: RingTarget, cam: Camera, plane: PlanePose) -> np.ndarray:
    """Tilt (rad) moves the outer ring by about its radius in px per rad; the centre is in px."""
    return np.array([cam.fx / plane.X0[2] * target.edges[-1]] * 2 + [1.0, 1.0])


def _restore_depth(img, plane: PlanePose, target: RingTarget, cam: Camera, n_angles: int) -> PlanePose:
    """A warm start may have a stale depth: put the edges back inside their sampling bands."""
    for _ in range(3):
        z = plane.X0[2]
        plane = _depth_from_profile(img, plane, target, cam, max(n_angles // 4, 64))
        if abs(plane.X0[2] / z - 1.0) < 1e-3:
            break
    return plane


def refine(
    img: np.ndarray,
    plane: PlanePose,
    target: RingTarget,
    cam: Camera,
    n_angles: int = 256,
    max_outer: int = 8,
    tol_px: float = 5e-3,
    inner_iter: int = 8,
) -> LowRankResult:
    """Iterate linearized TILT from `plane` (the ellipse estimate, or any guess in its basin)."""
    plane = _restore_depth(img, plane, target, cam, n_angles)
    step = np.inf
    it = 0
    while it < max_outer:
        it += 1
        # Coarse to fine: the first, largest step on half the angles, then the full sampling.
        angles = n_angles // 2 if it == 1 and max_outer > 1 else n_angles
        D, J, inside, grid = _unfold(img, plane, target, cam, angles)
        # TILT's normalization (D / ||D||_F, and its Jacobian) so shrinking contrast is no solution.
        nD = np.linalg.norm(D)
        Dn = D / nD
        Jf = J.reshape(-1, 4) / nD
        Jf = Jf - np.outer(Dn.ravel(), Dn.ravel() @ Jf)
        scale = _param_scale(target, cam, plane)
        lam = 1.0 / np.sqrt(max(D.shape))
        _, _, dq = inexact_alm(Dn, Jf / scale, lam, max_iter=inner_iter)
        plane = perturbed(plane, dq / scale, cam)
        step = float(np.max(np.abs(dq)))
        if step < tol_px and angles == n_angles:
            break
    plane = _depth_from_profile(img, plane, target, cam, max(n_angles // 4, 64))
    resid, sparse = rank_one_residual(D)
    # Segments without the ring's contrast (occluded, or the pose is wrong) count as outliers.
    sparse = min(1.0, sparse + grid.masked_fraction)
    return LowRankResult(plane, it, step < tol_px, step, resid, sparse, inside)


def rank_one_residual(D: np.ndarray) -> tuple[float, float]:
    """Distance of a normalized unfolding from rank one, in units of the ring contrast: RMS of the
    inliers (the noise level when the pose is right) and the share of samples off by more than a
    quarter of the contrast (occlusion, clutter)."""
    _, V = np.linalg.eigh(D.T @ D)
    v = V[:, -1]
    err = np.abs(D - np.outer(D @ v, v))
    outlier = err > 0.25
    rms = float(np.sqrt(np.mean(err[~outlier] ** 2))) if not outlier.all() else 1.0
    return rms, float(np.mean(outlier))


def track(
    img: np.ndarray, plane: PlanePose, target: RingTarget, cam: Camera, n_angles: int = 128, iters: int = 2
) -> LowRankResult:
    """Tracking from the previous frame's pose: fast grey-level matching of every unfolded row
    against their common radial profile (Gauss-Newton on the rank-one residual, the smooth
    counterpart of the TILT objective), a few milliseconds per frame."""
    step = np.inf
    resid = 0.0
    sparse = 0.0
    inside = 1.0
    for _ in range(iters):
        D, J, inside, grid = _unfold(img, plane, target, cam, n_angles)
        f = _depth_factor(grid, D, cam.fx / plane.X0[2], target)
        bands = list(np.unique(grid.band))
        band_index = np.searchsorted(bands, grid.band)
        # The common profile: the column median (robust to occluded rows), as a unit vector.
        v = np.median(D, axis=0)
        v /= np.linalg.norm(v)
        # Project out the profile: r = D (I - v v^T), and the same for J (cheaper than forming P).
        r = (D - np.outer(D @ v, v)).ravel()
        Jv = np.tensordot(J, v, axes=([1], [0]))  # (angles, 4)
        Jp = (J - Jv[:, None, :] * v[None, :, None]).reshape(-1, 4) / _param_scale(target, cam, plane)
        # Segments (one row, one band) that do not match the profile are dropped whole: an
        # occluder's edge tangent to a ring looks like a displaced ring edge, not like noise.
        seg_rms = np.sqrt(
            np.stack([np.mean(r.reshape(D.shape)[:, grid.band == k] ** 2, axis=1) for k in bands], axis=1)
        )
        keep_seg = seg_rms < 3.0 * np.median(seg_rms) + 1e-3
        w = keep_seg[:, band_index].ravel().astype(float)
        dq = np.linalg.lstsq(Jp * w[:, None], -r * w, rcond=None)[0]
        after = np.abs(r + Jp @ dq)
        outlier = after > 0.25
        sparse = min(1.0, float(np.mean(outlier)) + grid.masked_fraction)
        resid = float(np.sqrt(np.mean(after[~outlier] ** 2))) if not outlier.all() else 1.0
        plane = _scaled(perturbed(plane, dq / _param_scale(target, cam, plane), cam), f)
        step = float(np.max(np.abs(dq)))
    return LowRankResult(plane, iters, step < 0.05, step, resid, sparse, inside)


def _depth_from_profile(img, plane: PlanePose, target: RingTarget, cam: Camera, n_angles: int) -> PlanePose:
    """Rescale the depth so the edges of the unfolded profile sit at the known ring radii."""
    grid = Unfolding(target, cam.fx / plane.X0[2], n_angles, step_px=0.5)
    D = _sample(img, grid.pixels(plane, cam))
    valid = np.isfinite(D)
    if valid.mean() < 0.5:
        return plane
    D = np.where(valid, D, np.nanmedian(D, axis=0)[None, :])
    return _scaled(plane, _depth_factor(grid, grid.normalize(D)[0], cam.fx / plane.X0[2], target))


def _scaled(plane: PlanePose, f: float) -> PlanePose:
    return PlanePose(plane.X0 * f, plane.n, plane.e1, plane.e2)


def _depth_factor(grid: Unfolding, D: np.ndarray, px_per_mm: float, target: RingTarget) -> float:
    """Depth correction factor from a normalized unfolding: true over sampled edge radii.

    Blur moves the half-level contour of a curved edge toward its centre of curvature by about
    sigma^2 / (2 rho) (px): the image of each ring looks smaller, the target further away. sigma^2
    is measured from the width of the edge profiles themselves and the shift is added back.
    """
    prof = np.median(D, axis=0)
    found = []
    for k, r in enumerate(target.edges):
        sel = grid.band == k
        rho, frac = grid.rho[sel], prof[sel]
        d = rho[1] - rho[0]
        # Area method on the 0 -> 1 profile: it integrates to (rho_end - edge).
        edge = rho[-1] + 0.5 * d - np.sum(frac) * d
        slope = np.clip(np.gradient(frac, rho), 0.0, None)
        var_px = np.sum(slope * (rho - edge) ** 2) / max(np.sum(slope), 1e-12) * px_per_mm**2
        found.append((r, edge, var_px))
    r, edge, var_px = map(np.array, zip(*found))
    # Interpolating the samples widens the measured profile by about 1/6 px^2 (bilinear).
    sigma2 = max(float(np.median(var_px)) - 1.0 / 6.0, 0.0)
    edge = edge + sigma2 / (2.0 * edge * px_per_mm**2)
    return float(np.average(r / edge, weights=r**2))
