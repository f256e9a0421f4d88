"""Stage 1, the fast estimate: ring-edge ellipses, then the pose from the conics.

1. Detection: Otsu threshold, contours, ellipse fits; concentric groups are matched to the
   configured ring pattern (radius ratios and the black/white polarity of each edge).
2. Sub-pixel edges: grey-level profiles along the ellipse normals, each edge located by the
   area (first-moment) method, which is unbiased for a symmetric blur and uses every sample.
3. A robust conic fit per edge (algebraic fit with Hartley normalization, outliers rejected by
   their Sampson distance), so occluded arcs drop out; an edge whose conic still fits several
   times worse than the others' is set aside.
4. Pose: the image of the circle centre is NOT the ellipse centre under tilt (the near side of a
   tilted circle is magnified more): it is the point whose polar line is the same for every
   concentric ring, i.e. the distinct generalized eigenvector of a pair of ring conics. Its common
   polar is the plane's vanishing line, which gives the normal directly; using several rings this
   way removes the two-fold ambiguity a single conic leaves. The depth follows from the known ring
   radii in the rectified conics.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from gateway.errors import CellgateError

from .camera import Camera, PlanePose, plane_from_centre_normal
from .target import RingTarget

FOREIGN_RMS_RATIO = 3.0  # an edge's conic this many times worse than the edges' median is set aside
FOREIGN_RMS_MIN_PX = 0.1  # ... when worse than this too (the median is ~0.03 px at noise 2 grey)


class TargetNotFound(CellgateError, ValueError):
    """No usable target in the image; the message says why (one line)."""


@dataclass
class EdgeFit:
    """One ring edge: its index, sub-pixel points (ideal pinhole pixels), conic (pixels) and fit quality."""

    k: int
    points: np.ndarray
    conic: np.ndarray
    rms_px: float
    inlier_fraction: float


@dataclass
class EllipseEstimate:
    plane: PlanePose
    centre_px: np.ndarray  # image of the circle centre (eccentricity corrected)
    naive_centre_px: np.ndarray  # mean of the ellipse centres (what a naive fit would report)
    edges: list[EdgeFit] = field(default_factory=list)
    residual_px: float = 0.0
    visible_fraction: float = 1.0


def _corners(img: np.ndarray, x: np.ndarray, y: np.ndarray):
    h, w = img.shape
    x0 = np.floor(x)
    y0 = np.floor(y)
    ok = (x0 >= 0) & (y0 >= 0) & (x0 < w - 1) & (y0 < h - 1)
    xi = np.where(ok, x0, 0).astype(np.intp)
    yi = np.where(ok, y0, 0).astype(np.intp)
    a = img[yi, xi]
    b = img[yi, xi + 1]
    c = img[yi + 1, xi]
    d = img[yi + 1, xi + 1]
    return ok, x - x0, y - y0, a, b, c, d


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Exact bilinear interpolation (OpenCV's remap quantizes positions to 1/32 px); NaN outside."""
    ok, fx, fy, a, b, c, d = _corners(img, x, y)
    out = (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy
    return np.where(ok, out, np.nan)


# --- detection ---------------------------------------------------------------------------------
@dataclass
class _Blob:
    centre: np.ndarray
    axes: np.ndarray  # full axes (w, h) as OpenCV gives them
    angle: float
    dark_inside: bool

    @property
    def radius(self) -> float:
        return 0.5 * float(np.sqrt(self.axes[0] * self.axes[1]))


def _ellipse_points(centre, axes, angle_deg, t):
    a, b = 0.5 * axes[0], 0.5 * axes[1]
    th = np.radians(angle_deg)
    ct, st = np.cos(th), np.sin(th)
    x, y = a * np.cos(t), b * np.sin(t)
    nx, ny = b * np.cos(t), a * np.sin(t)
    nn = np.hypot(nx, ny)
    P = np.stack([centre[0] + ct * x - st * y, centre[1] + st * x + ct * y], axis=-1)
    N = np.stack([(ct * nx - st * ny) / nn, (st * nx + ct * ny) / nn], axis=-1)
    return P, N


def _blobs(gray: np.ndarray) -> list[_Blob]:
    """Ellipse-shaped contours of the binarized image (half resolution for large frames)."""
    scale = 2.0 if gray.shape[1] > 1200 else 1.0
    small = cv2.pyrDown(gray) if scale == 2.0 else gray
    _, binary = cv2.threshold(small, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    contours, _ = cv2.findContours(binary, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    out = []
    t = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    rng = np.random.default_rng(0)
    for c in contours:
        if len(c) < 16:
            continue
        (cx, cy), (w, h), ang = cv2.fitEllipse(c)
        area = cv2.contourArea(c)
        if not 0.9 < area / (np.pi * w * h / 4 + 1e-9) < 1.1:
            # A ring merged with an occluder or cut by the border: the ellipse of its longest arc.
            arc = _arc_ellipse(c.reshape(-1, 2).astype(np.float32), rng)
            if arc is None:
                continue
            (cx, cy), (w, h), ang = arc
        if min(w, h) < 4 or min(w, h) < 0.5 * max(w, h):
            continue
        centre = (np.array([cx, cy]) + 0.5) * scale - 0.5
        axes = np.array([w, h]) * scale
        P, N = _ellipse_points(centre, axes, ang, t)
        step = min(2.0, 0.1 * min(axes))
        inside = bilinear(gray, *(P - step * N).T)
        outside = bilinear(gray, *(P + step * N).T)
        if np.isnan(inside).any() or np.isnan(outside).any():
            continue
        out.append(_Blob(centre, axes, ang, bool(np.mean(inside) < np.mean(outside))))
    return out


def _arc_ellipse(pts: np.ndarray, rng: np.random.Generator, tries: int = 40):
    """RANSAC ellipse through a contour's points: the one that explains most of them (within 1 px,
    covering at least half its own perimeter), or None. Finds a ring edge whose contour runs on
    along an occluder's outline."""
    if len(pts) < 40:
        return None
    best, best_count = None, 0
    for _ in range(tries):
        start = int(rng.integers(len(pts)))
        # Five points spread along a quarter of the contour: they lie on one arc more often than not.
        idx = (start + np.linspace(0, len(pts) // 4, 6).astype(int)) % len(pts)
        try:
            (cx, cy), (w, h), ang = cv2.fitEllipse(pts[idx])
        except cv2.error:
            continue
        if not (min(w, h) >= 4 and min(w, h) >= 0.5 * max(w, h) and max(w, h) < 1e5):
            continue
        d = _ellipse_distance(pts, (cx, cy), (w, h), ang)
        count = int(np.count_nonzero(d < 1.0))
        if count > best_count:
            best, best_count = ((cx, cy), (w, h), ang), count
    if best is None:
        return None
    perimeter = np.pi * 0.5 * (best[1][0] + best[1][1])
    inliers = pts[_ellipse_distance(pts, *best) < 1.0]
    if len(inliers) < 0.5 * perimeter or len(inliers) < 20:
        return None
    return cv2.fitEllipse(inliers)


def _ellipse_distance(pts, centre, axes, angle_deg) -> np.ndarray:
    """Approximate distance (px) of points from an ellipse (radial, in its normalized frame)."""
    th = np.radians(angle_deg)
    d = pts - np.asarray(centre, np.float32)
    x = d[:, 0] * np.cos(th) + d[:, 1] * np.sin(th)
    y = -d[:, 0] * np.sin(th) + d[:, 1] * np.cos(th)
    a, b = 0.5 * axes[0], 0.5 * axes[1]
    r = np.hypot(x / a, y / b)
    return np.abs(r - 1.0) * np.sqrt(a * b)


def detect(gray: np.ndarray, target: RingTarget) -> tuple[dict[int, _Blob], float]:
    """Ring edges found in the image, as {edge index: blob}, and the scale (px per mm)."""
    blobs = _blobs(gray)
    edges = target.edges
    best: tuple[int, float, dict[int, _Blob], float] | None = None
    for i, b in enumerate(blobs):
        group = [o for o in blobs if np.linalg.norm(o.centre - b.centre) < 2.0 + 0.05 * b.radius]
        for k, r in enumerate(edges):
            if target.dark_inside(k) != b.dark_inside:
                continue
            s = b.radius / r
            match: dict[int, _Blob] = {}
            err = 0.0
            for m, rm in enumerate(edges):
                cands = [
                    o
                    for o in group
                    if o.dark_inside == target.dark_inside(m) and abs(o.radius - s * rm) < 0.04 * s * rm + 1.0
                ]
                if cands:
                    o = min(cands, key=lambda o: abs(o.radius - s * rm))
                    match[m] = o
                    err += abs(o.radius - s * rm) / (s * rm)
            key = (len(match), -err)
            if best is None or key > (best[0], best[1]):
                best = (len(match), -err, match, s)
        del i
    if best is None or best[0] == 0:
        raise TargetNotFound("no ring target found (no concentric ellipses matching target.ring_edges_mm)")
    n_needed = min(3, len(edges))
    if best[0] < n_needed:
        raise TargetNotFound(
            f"target not recognized: only {best[0]} of {len(edges)} ring edges found (need {n_needed})"
        )
    match = best[2]
    s = float(np.mean([match[m].radius / edges[m] for m in match]))
    return match, s


# --- sub-pixel edges and conics ----------------------------------------------------------------
def fit_conic(pts: np.ndarray) -> np.ndarray:
    """Symmetric 3x3 conic matrix C (x^T C x = 0) through points (N, 2), Hartley-normalized."""
    m = pts.mean(axis=0)
    s = np.sqrt(2.0) / np.mean(np.linalg.norm(pts - m, axis=1))
    x, y = ((pts - m) * s).T
    A = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=1)
    a, b, c, d, e, f = np.linalg.svd(A, full_matrices=False)[2][-1]
    Cn = np.array([[a, b / 2, d / 2], [b / 2, c, e / 2], [d / 2, e / 2, f]])
    T = np.array([[s, 0, -s * m[0]], [0, s, -s * m[1]], [0, 0, 1]])
    C = T.T @ Cn @ T
    return C / np.linalg.norm(C)


def sampson(C: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """First-order geometric distance (px) of points to a conic."""
    X = np.column_stack([pts, np.ones(len(pts))])
    CX = X @ C
    num = np.einsum("ij,ij->i", X, CX)
    grad = 2 * np.hypot(CX[:, 0], CX[:, 1])
    return num / np.maximum(grad, 1e-300)


def conic_centre(C: np.ndarray) -> np.ndarray:
    return np.linalg.solve(C[:2, :2], -C[:2, 2])


def edge_profiles(
    img: np.ndarray, blob: _Blob, dark_inside: bool, half_width: float, n_profiles: int
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel edge points along the normals of a coarse ellipse, and which profiles are usable."""
    t = np.linspace(0, 2 * np.pi, n_profiles, endpoint=False)
    P, N = _ellipse_points(blob.centre, blob.axes, blob.angle, t)
    ds = 0.25
    s = np.arange(-half_width, half_width + 1e-9, ds)
    X = P[:, None, 0] + s[None, :] * N[:, None, 0]
    Y = P[:, None, 1] + s[None, :] * N[:, None, 1]
    prof = bilinear(img, X, Y)
    lo = prof[:, :3].mean(axis=1)
    hi = prof[:, -3:].mean(axis=1)
    contrast = hi - lo if dark_inside else lo - hi
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = (prof - lo[:, None]) / (hi - lo)[:, None]
    # Area method: for a step from lo to hi the normalized profile integrates to (s_end - s_edge).
    offset = s[-1] + 0.5 * ds - np.sum(frac, axis=1) * ds
    ok = np.isfinite(offset) & (contrast > 25.0) & (np.abs(offset) < half_width - 1.0)
    # A profile crossed by a foreign edge (occluder, clutter) is not monotone: reject it.
    d = np.diff(prof, axis=1) * (1 if dark_inside else -1)
    ok &= np.nan_to_num(np.min(d, axis=1), nan=-1e9) > -0.35 * np.maximum(contrast, 1.0)
    pts = P + offset[:, None] * N
    return pts, ok


def conic_to_blob(C: np.ndarray, dark_inside: bool) -> _Blob | None:
    """Centre, full axes and angle (OpenCV convention) of an ellipse conic; None if not an ellipse."""
    A = C[:2, :2]
    try:
        c = conic_centre(C)
    except np.linalg.LinAlgError:
        return None
    k = -(np.append(c, 1.0) @ C @ np.append(c, 1.0))
    w, V = np.linalg.eigh(A / k)
    if not np.all(w > 0):
        return None
    axes = 2.0 / np.sqrt(w)
    angle = float(np.degrees(np.arctan2(V[1, 0], V[0, 0])))
    return _Blob(c, axes, angle, dark_inside)


def _robust_conic(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Conic through the points with outliers (Sampson distance > 4 sigma, MAD) removed."""
    inl = np.ones(len(pts), bool)
    for _ in range(3):
        C = fit_conic(pts[inl])
        r = sampson(C, pts)
        scale = 1.4826 * np.median(np.abs(r[inl])) + 1e-4
        inl = np.abs(r) < max(4.0 * scale, 0.05)
        if inl.sum() < 20:
            return None
    return fit_conic(pts[inl]), inl


def refine_edge(img, blob, k, dark_inside, half_width, cam: Camera) -> EdgeFit | None:
    """Sub-pixel conic of one ring edge; the profiles are re-centred on the first fit so that the
    edge sits mid-window (the coarse contour can be a pixel or more off)."""
    circumference = np.pi * blob.axes.sum() / 2
    n = int(np.clip(circumference, 64, 2048))
    for n_pass in (max(n // 4, 64), n):  # a sparse pass to re-centre, then every pixel of the edge
        pts, ok = edge_profiles(img, blob, dark_inside, half_width, n_pass)
        if ok.sum() < 20:
            return None
        fit = _robust_conic(pts[ok])
        if fit is None:
            return None
        nxt = conic_to_blob(fit[0], dark_inside)
        if nxt is None:
            return None
        blob = nxt
    pts_u = cam.undistort_pixels(pts[ok][fit[1]])
    fit_u = _robust_conic(pts_u)
    if fit_u is None:
        return None
    C, inl = fit_u
    r = sampson(C, pts_u[inl])
    return EdgeFit(k, pts_u[inl], C, float(np.sqrt(np.mean(r**2))), float(inl.sum() / n))


def _alike(fits: list[EdgeFit]) -> list[EdgeFit]:
    """The edges whose conics fit about as well as the others': one that fits several times worse
    followed a foreign edge (an occluder's) over much of its arc. Seen: one ring at 1.7 px RMS
    beside six at 0.03 px, a quarter of the plate occluded."""
    if len(fits) < 3:
        return fits
    limit = max(FOREIGN_RMS_RATIO * float(np.median([f.rms_px for f in fits])), FOREIGN_RMS_MIN_PX)
    return [f for f in fits if f.rms_px <= limit]


# --- pose from the concentric conics -----------------------------------------------------------
def centre_from_conics(Qs: list[np.ndarray], weights: list[float]) -> np.ndarray:
    """Image of the common centre (homogeneous, z = 1) of concentric circles from their conics.

    For two concentric circles the pencil Q_a - mu Q_b has one distinct eigenvalue whose
    eigenvector is the centre's image (the pole of the vanishing line w.r.t. both)."""
    acc = np.zeros(3)
    wsum = 0.0
    outer = Qs[-1]
    for Q, w in zip(Qs[:-1], weights[:-1]):
        mu, V = np.linalg.eig(np.linalg.solve(Q, outer))
        mu = mu.real
        gaps = [abs(mu[i] - mu[(i + 1) % 3]) * abs(mu[i] - mu[(i + 2) % 3]) for i in range(3)]
        c = V[:, int(np.argmax(gaps))].real
        acc += w * c / c[2]
        wsum += w
    return acc / wsum


def pose_from_conics(fits: list[EdgeFit], target: RingTarget, cam: Camera) -> tuple[PlanePose, np.ndarray]:
    """Plane pose (camera frame) and the centre's image (px) from >= 2 concentric ring conics."""
    K = cam.K
    Qs = [K.T @ f.conic @ K for f in fits]
    Qs = [Q / np.linalg.norm(Q) for Q in Qs]
    r = np.array([target.edges[f.k] for f in fits])
    w = [(r[-1] ** 2 - rk**2) ** 2 + 1e-9 for rk in r]
    c = centre_from_conics(Qs, w)
    # Vanishing line = common polar of the centre; in normalized coordinates it is the normal.
    ls = []
    for Q in Qs:
        lv = Q @ c
        lv /= np.linalg.norm(lv)
        ls.append(lv if lv[2] < 0 else -lv)
    n = np.average(ls, axis=0, weights=r**5)  # normal error of ring k ~ 1/r^2, its noise ~ 1/sqrt(r)
    n /= np.linalg.norm(n)
    plane1 = plane_from_centre_normal(c, n)
    H1 = np.column_stack([plane1.e1, plane1.e2, c])
    lam2 = []
    for Q, rk in zip(Qs, r):
        M = H1.T @ Q @ H1
        lam2.append(-(rk**2) * 0.5 * (M[0, 0] + M[1, 1]) / M[2, 2])
    lam = float(np.sqrt(np.average(lam2, weights=r**2)))
    centre_px = (K @ c)[:2]
    return plane_from_centre_normal(lam * c, n), centre_px


def estimate(gray: np.ndarray, target: RingTarget, cam: Camera) -> EllipseEstimate:
    """Stage 1 on a grayscale image; raises TargetNotFound with the reason when it cannot."""
    match, s = detect(gray, target)
    img = gray  # sampled directly: bilinear() promotes to float
    edges = target.edges
    gaps = np.diff(np.concatenate([[0.0], edges, [target.plate_mm]]))
    ref = max(match, key=lambda m: edges[m])
    fits: list[EdgeFit] = []
    for k in range(len(edges)):
        blob = match.get(k)
        if blob is None:  # occluded or merged: predict it from the largest edge found
            b = match[ref]
            blob = _Blob(b.centre, b.axes * edges[k] / edges[ref], b.angle, target.dark_inside(k))
        half = float(np.clip(0.45 * s * min(gaps[k], gaps[k + 1]), 2.0, 4.0))
        f = refine_edge(img, blob, k, target.dark_inside(k), half, cam)
        if f is not None and f.inlier_fraction > 0.3:
            fits.append(f)
    fits = _alike(fits)
    if len(fits) < 2:
        raise TargetNotFound(f"only {len(fits)} ring edge(s) could be fitted (need 2)")
    plane, centre_px = pose_from_conics(fits, target, cam)
    naive = np.mean([conic_centre(f.conic) for f in fits], axis=0)
    res = float(np.sqrt(np.mean(np.concatenate([sampson(f.conic, f.points) ** 2 for f in fits]))))
    visible = float(np.mean([f.inlier_fraction for f in fits] + [0.0] * (len(edges) - len(fits))))
    return EllipseEstimate(plane, centre_px, naive, fits, res, visible)
