"""Surface normal at the drilling point from four laser spots (paper 001, eqs. 7-15, and beyond).

Methods (all give the normal in the tool frame, oriented toward the tool: n_z < 0):

- `plane`: least-squares plane through the spots: the eigenvector of the smallest eigenvalue of the
  centred scatter matrix (eqs. 7, 8, 14, 15).
- `mls`: moving least squares: the same with weights exp(-d^2/s^2) (eqs. 9, 10), d the distance of a
  spot from the drilling point (the computation point M), iterated as the drilling point moves.
- `quadric`: curvature-corrected: a paraboloid z = c + g.x + k |x|^2 / 2 with a fitted isotropic
  curvature k, in the plane's frame; the normal is taken at the drilling point, not at the spots'
  centroid (which is where a plane's normal belongs on a curved panel). Four spots leave k poorly
  determined (not at all when they are concyclic about the drilling point), so k carries a ridge
  prior toward 0; it helps on doubly curved panels and is the wrong model for a cylinder.
- `radius`: curvature-corrected with the panel's known curvature (config `laser.panel`, from CAD):
  only the tangent plane is fitted, so one degree of freedom is left to check the fit.

The drilling point is where the tool axis (+Z_tool from the tool origin) meets the fitted surface.
The plane residual (RMS distance of the spots from the LS plane) is always reported: it flags
curvature, holes and fastener heads. The residual a panel of `validity.min_radius_mm` gives at the
measured spot pattern (`curvature_residual`) is allowed on top of `validity.max_residual_mm`, and a
refusal says whether curvature or one outlying spot explains the residual better. The estimate is
refused (valid false, with the reason) for a missing or out-of-range reading, a degenerate spot
pattern, a residual above the limit, an implausible fitted curvature or a tilt beyond the limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gateway.config.laser import LaserConfig, NormalValidityConfig, PanelConfig

from .sensors import SensorArray

METHODS = ("plane", "mls", "quadric", "radius")
_MIN_RADIUS_MM = 20.0  # a fitted radius below this is a spike, not an aircraft panel
_RIDGE = 1e-2  # tiny: only picks the least-norm curvature, never biases what the spots determine
# Four spots cannot tell curvature from one raised spot; a residual that would need a panel tighter
# than this (aircraft skin this sensor head measures is flatter) is blamed on one spot.
_PLAUSIBLE_RADIUS_MM = 300.0


@dataclass(frozen=True)
class NormalEstimate:
    """One measurement. normal/point_mm/tilt_deg are None when no estimate could be made at all."""

    valid: bool
    reason: str
    method: str
    normal: np.ndarray | None = None
    tilt_deg: float | None = None
    residual_mm: float | None = None
    model_residual_mm: float | None = None
    point_mm: np.ndarray | None = None
    spots_mm: np.ndarray | None = field(default=None, repr=False)

    def to_json(self) -> dict:
        """The `cellgate laser normal --json` object (contract keys first)."""

        def vec(v):
            return None if v is None else [float(c) for c in v]

        return {
            "normal": vec(self.normal),
            "tilt_deg": self.tilt_deg,
            "residual_mm": self.residual_mm,
            "valid": self.valid,
            "reason": self.reason,
            "method": self.method,
            "model_residual_mm": self.model_residual_mm,
            "point_mm": vec(self.point_mm),
        }


def fit_plane(points, weights=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Weighted) least-squares plane: centroid, unit normal (n_z <= 0) and the scatter's eigenvalues."""
    q = np.asarray(points, float)
    w = np.ones(len(q)) if weights is None else np.asarray(weights, float)
    m = (w[:, None] * q).sum(axis=0) / w.sum()
    dq = q - m
    scatter = (w[:, None] * dq).T @ dq
    evals, evecs = np.linalg.eigh(scatter)
    n = evecs[:, 0]
    return m, (-n if n[2] > 0 else n), evals


def tilt_deg(normal) -> float:
    """Angle between +Z_tool and -normal, degrees."""
    return float(np.degrees(np.arccos(np.clip(-normal[2], -1.0, 1.0))))


def axis_hit(normal, point) -> np.ndarray:
    """Where the tool axis meets the plane through `point` with `normal`."""
    return np.array([0.0, 0.0, float(normal @ point) / normal[2]])


def curvature_residual(spots, centroid, normal) -> float:
    """RMS plane residual (mm) the spots would show on a panel of curvature 1/mm (radius 1 mm).

    Scale it by 1/R for a panel of radius R. In the plane's frame a panel is z = x^T K x / 2; the
    plane fit removes [1, x, y], so the residual is W^T h with W the null space of those columns:
    for each null vector w, w.h = tr(K M) / 2 with M = sum w_i x_i x_i^T. Over cylinders and
    spheres of either sign (0 <= K <= k I, or -k I <= K <= 0) its largest value is k/2 times the
    sum of M's positive (or negative) eigenvalues.
    """
    e1 = np.cross([0.0, 1.0, 0.0], normal)
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.cross([1.0, 0.0, 0.0], normal)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    xy = (np.asarray(spots, float) - centroid) @ np.stack([e1, e2]).T
    a = np.column_stack([np.ones(len(xy)), xy])
    null = np.linalg.svd(a, full_matrices=True)[0][:, 3:]
    worst = []
    for w in null.T:
        eig = np.linalg.eigvalsh(np.einsum("i,ij,ik->jk", w, xy, xy))
        worst.append(0.5 * max(eig[eig > 0].sum(), -eig[eig < 0].sum()))
    return float(np.sqrt(np.sum(np.square(worst)) / len(xy)))


class NormalEstimator:
    """Readings (4,) -> NormalEstimate, for a calibrated sensor array and one method."""

    def __init__(
        self,
        sensors: SensorArray,
        method: str = "plane",
        mls_scale_mm: float = 10.0,
        panel: PanelConfig | None = None,
        validity: NormalValidityConfig | None = None,
    ):
        if method not in METHODS:
            raise ValueError(f"unknown normal method {method!r}; choose one of {', '.join(METHODS)}")
        panel = panel or PanelConfig()
        if method == "radius" and panel.shape == "plane":
            raise ValueError("method 'radius' needs laser.panel with shape sphere or cylinder and radius_mm")
        self.sensors = sensors
        self.method = method
        self.s = mls_scale_mm
        self.panel = panel
        self.validity = validity or NormalValidityConfig()

    @classmethod
    def from_config(
        cls, laser: LaserConfig, sensors: SensorArray, method: str | None = None
    ) -> NormalEstimator:
        return cls(sensors, method or laser.method, laser.mls_scale_mm, laser.panel, laser.validity)

    def estimate(self, readings) -> NormalEstimate:
        r = np.asarray(readings, dtype=float)
        if r.shape != (self.sensors.count,):
            return self._refuse(f"expected {self.sensors.count} readings, got shape {r.shape}")
        near, far = self.sensors.range_mm
        for i, v in enumerate(r):
            if not math.isfinite(v):
                return self._refuse(f"sensor {i + 1}: no reading (out of range or no return)")
            if not near <= v <= far:
                return self._refuse(
                    f"sensor {i + 1}: reading {v:g} mm is outside the range {near:g}-{far:g} mm: "
                    "bring the panel to the working stand-off (laser.standoff_mm, laser.range_mm)"
                )
        spots = self.sensors.spots(r)
        m, n, evals = fit_plane(spots)
        # Spots nearly on a line (stand-off at the beams' crossing) do not define a plane.
        if evals[1] < 1e-6 * max(evals[2], 1e-12) or evals[1] < 1.0:
            return self._refuse(
                "spots are (nearly) collinear or coincident: stand-off near the beams' crossing"
            )
        plane_rms = float(np.sqrt(max(evals[0], 0.0) / len(spots)))
        point = axis_hit(n, m)
        model_rms = plane_rms
        if self.method == "mls":
            for _ in range(3):
                w = np.exp(-np.sum((spots - point) ** 2, axis=1) / self.s**2)
                m, n, _ = fit_plane(spots, w)
                point = axis_hit(n, m)
            model_rms = float(np.sqrt(np.sum(w * ((spots - m) @ n) ** 2) / w.sum()))
        elif self.method in ("quadric", "radius"):
            n, point, model_rms, radius = self._curved(spots, n, point)
            if self.method == "quadric" and abs(radius) < _MIN_RADIUS_MM:
                return self._result(
                    False,
                    f"fitted radius {radius:.1f} mm is implausible: a spot on a hole or fastener head",
                    n,
                    plane_rms,
                    model_rms,
                    point,
                    spots,
                )
        refusal = self._residual_refusal(spots, m, n, plane_rms, model_rms)
        if refusal:
            return self._result(False, refusal, n, plane_rms, model_rms, point, spots)
        if tilt_deg(n) > self.validity.max_tilt_deg:
            return self._result(
                False,
                f"tilt {tilt_deg(n):.2f} deg > {self.validity.max_tilt_deg:g} deg",
                n,
                plane_rms,
                model_rms,
                point,
                spots,
            )
        return self._result(True, "ok", n, plane_rms, model_rms, point, spots)

    def _residual_refusal(self, spots, m, n, plane_rms, model_rms) -> str | None:
        """Why the residual is too large, naming the likely cause and the key to set; None if it is not."""
        v = self.validity
        if self.method == "radius":
            # The known-radius model leaves a spare degree of freedom of its own to check against.
            if model_rms <= v.max_residual_mm:
                return None
            return (
                f"curved-model residual {model_rms * 1000:.1f} um > {v.max_residual_mm * 1000:g} um: "
                "a spot on a hole or fastener head, or laser.panel (radius_mm, axis) is not this panel"
            )
        # The quadric uses the spare degree of freedom up and the MLS weights only shift it, so
        # those are checked by the plane residual, as the plane is.
        per_curvature = curvature_residual(spots, m, n)
        allowed = per_curvature / v.min_radius_mm
        limit = v.max_residual_mm + allowed
        if plane_rms <= limit:
            return None
        needed = per_curvature / plane_rms  # the largest radius whose curvature alone gives this residual
        head = (
            f"plane residual {plane_rms * 1000:.1f} um > {limit * 1000:.1f} um "
            f"({allowed * 1000:.1f} um for a panel of R >= {v.min_radius_mm:g} mm + "
            f"{v.max_residual_mm * 1000:g} um): "
        )
        if needed >= _PLAUSIBLE_RADIUS_MM:
            return head + (
                f"likely curvature, the spots fit a panel of R <= {needed:.0f} mm; if it is that "
                f"curved set laser.validity.min_radius_mm <= {needed:.0f} or laser.panel with method "
                "radius, otherwise a spot is on a fastener head or a hole edge"
            )
        return head + (
            f"likely an outlying spot (a fastener head, a hole edge or debris under one beam): only a "
            f"panel of R {needed:.0f} mm would explain it; move the drilling point, or set "
            "laser.validity.min_radius_mm if the panel really is that curved"
        )

    # -- curvature correction -----------------------------------------------------------------------
    def _curved(self, spots, n, point) -> tuple[np.ndarray, np.ndarray, float, float]:
        """Fit the curved model in the tangent frame at the drilling point; re-centre twice."""
        for _ in range(3):
            e1 = np.cross([0.0, 1.0, 0.0], n)
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(n, e1)
            local = (spots - point) @ np.stack([e1, e2, n]).T
            x, y, z = local.T
            k2 = self._known_curvature(n, e1, e2)
            if k2 is None:  # quadric: isotropic curvature fitted with the tangent plane
                a = np.stack([np.ones_like(x), x, y, 0.5 * x * x, x * y, 0.5 * y * y], axis=1)
                # Four spots leave one degree of freedom for the three curvatures: take the smallest
                # curvature that explains the data (a ridge on k only, so the plane part stays free).
                prior = np.hstack([np.zeros((3, 3)), _RIDGE * np.eye(3)])
                coef, *_ = np.linalg.lstsq(np.vstack([a, prior]), np.append(z, np.zeros(3)), rcond=None)
                c0, gx, gy, kxx, kxy, kyy = coef
                k2 = np.array([[kxx, kxy], [kxy, kyy]])
                resid = z - a @ coef
            else:
                quad = 0.5 * np.einsum("ni,ij,nj->n", local[:, :2], k2, local[:, :2])
                a = np.stack([np.ones_like(x), x, y], axis=1)
                coef, *_ = np.linalg.lstsq(a, z - quad, rcond=None)
                c0, gx, gy = coef
                resid = z - quad - a @ coef
            # Drilling point: the tool axis point whose local height lies on the model (Newton, 3 steps).
            t = 0.0
            for _ in range(3):
                xy = t * np.array([e1[2], e2[2]])
                h = c0 + np.array([gx, gy]) @ xy + 0.5 * xy @ k2 @ xy
                grad = np.array([gx, gy]) + k2 @ xy
                f = t * n[2] - h
                df = n[2] - grad @ np.array([e1[2], e2[2]])
                t -= f / df
            xy = t * np.array([e1[2], e2[2]])
            grad = np.array([gx, gy]) + k2 @ xy
            new_n = n - grad[0] * e1 - grad[1] * e2
            new_n /= np.linalg.norm(new_n)
            point = point + t * np.array([0.0, 0.0, 1.0])
            n = -new_n if new_n[2] > 0 else new_n
        kmax = float(np.max(np.abs(np.linalg.eigvalsh(k2))))
        radius = math.inf if kmax < 1e-12 else 1.0 / kmax
        return n, point, float(np.sqrt(np.mean(resid**2))), radius

    def _known_curvature(self, n, e1, e2) -> np.ndarray | None:
        """The 2x2 curvature of the height z(x, y) in the tangent frame from config, or None to fit it."""
        if self.method == "quadric":
            return None
        k = -1.0 / self.panel.radius_mm  # bulging toward the tool: the height falls away from the point
        if self.panel.shape == "sphere":
            return np.eye(2) * k
        a = np.asarray(self.panel.axis, float)
        a_t = a - (a @ n) * n
        e = np.cross(n, a_t / np.linalg.norm(a_t))
        e2d = np.array([e @ e1, e @ e2])
        return k * np.outer(e2d, e2d)

    # -- results -------------------------------------------------------------------------------------
    def _refuse(self, reason: str) -> NormalEstimate:
        return NormalEstimate(False, reason, self.method)

    def _result(self, valid, reason, n, plane_rms, model_rms, point, spots) -> NormalEstimate:
        return NormalEstimate(valid, reason, self.method, n, tilt_deg(n), plane_rms, model_rms, point, spots)
