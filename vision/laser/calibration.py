"""Laser sensor calibration from plate poses (paper 001, eqs. 4-6, and beyond).

Each pose k gives, for sensor i, one equation n_k . p_i + l_ik (n_k . u_i) = d_k (eq. 4).

- `lsq` (default): for each sensor, a linear least-squares solution over all poses, then a nonlinear
  refinement with |u_i| = 1 built in (u_i is a rotation of the linear direction), with
  scipy.optimize.least_squares; then all beams together, weighted by the covariance the tracker's
  plane error gives the four equations of one pose (a tilted plane moves every spot's equation
  in proportion to its distance from the tilt's pivot; an offset moves them all): generalized least
  squares, whose covariance gives each beam's spot and direction sigma. The unknowns are taken
  about the mean reading l0 (the spot s_i = p_i + l0 u_i and u_i), which decouples them;
  p_i = s_i - l0 u_i is what is stored. The data are checked first and a calibration that cannot
  be trusted is refused with the reason.
- `paper6`: the paper's method, for comparison: the first six poses, the 6x6 system of eq. 6 solved
  exactly (LU; the paper uses Gaussian elimination with full pivoting, the same solution up to
  round-off), u_i left unnormalized as the paper does.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.linalg
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from gateway.config.laser import CalibrationLimitsConfig
from gateway.errors import CellgateError

from .planes import PlaneData
from .sensors import SensorArray

METHODS = ("lsq", "paper6")


class CalibrationRefused(CellgateError, ValueError):
    """The data cannot determine the sensors; the message says why (one line)."""


@dataclass(frozen=True)
class SensorFit:
    """Per-sensor outcome: residual RMS and max (mm), predicted 1-sigma spot (mm) and direction (deg)."""

    rms_mm: float
    max_residual_mm: float
    spot_sigma_mm: float
    direction_sigma_deg: float
    condition: float


@dataclass(frozen=True)
class Calibration:
    """A calibration: the sensor array plus how well the data determined it."""

    sensors: SensorArray
    rms_mm: float
    condition: float
    method: str
    poses: int
    fits: tuple[SensorFit, ...]

    def to_json(self) -> dict:
        """The CAL.json object (contract keys first: sensors, rms_mm, condition)."""
        return {
            "sensors": [
                {
                    "origin_mm": [float(v) for v in o],
                    "direction": [float(v) for v in u],
                    "rms_mm": f.rms_mm,
                    "max_residual_mm": f.max_residual_mm,
                    "spot_sigma_mm": _none_if_nan(f.spot_sigma_mm),
                    "direction_sigma_deg": _none_if_nan(f.direction_sigma_deg),
                }
                for o, u, f in zip(self.sensors.origins, self.sensors.directions, self.fits)
            ],
            "rms_mm": self.rms_mm,
            "condition": self.condition,
            "method": self.method,
            "poses": self.poses,
            "range_mm": [float(v) for v in self.sensors.range_mm],
        }


def _none_if_nan(v: float) -> float | None:
    return None if math.isnan(v) else v


def calibrate(
    data: PlaneData,
    range_mm=(80.0, 160.0),
    method: str = "lsq",
    limits: CalibrationLimitsConfig | None = None,
    working_readings=None,
    tracker: TrackerError | None = None,
) -> Calibration:
    """Calibrate the sensors from plate poses; CalibrationRefused when the data cannot determine them.

    working_readings: the readings (4,) at the working stand-off, where the predicted spot sigma is
    taken (default: each sensor's mean reading). tracker: the error model of the tracker's planes
    and the readings (default: 5 um, 0.005 deg, 1 um), for the joint weighted refinement.
    """
    if method not in METHODS:
        raise ValueError(f"unknown calibration method {method!r}; choose one of {', '.join(METHODS)}")
    limits = limits or CalibrationLimitsConfig()
    data.check_range(range_mm)
    n_sensors = data.readings.shape[1]
    lw = data.readings.mean(axis=0) if working_readings is None else np.asarray(working_readings, float)
    if method == "paper6":
        return _paper6(data, range_mm, lw)
    _check_design(data, limits)
    conds = [_condition(data.normals, data.readings[:, i]) for i in range(n_sensors)]
    worst = int(np.argmax(conds))
    if conds[worst] > limits.max_condition:
        raise CalibrationRefused(
            f"sensor {worst + 1}: condition number {conds[worst]:.0f} > {limits.max_condition:g}: "
            "the poses do not separate the beam origin from its direction (vary tilt and stand-off together)"
        )
    origins, directions, fits = [], [], []
    for i in range(n_sensors):
        p, u, fit = _fit_sensor(data.normals, data.d, data.readings[:, i], lw[i], conds[i], i, limits)
        origins.append(p)
        directions.append(u)
        fits.append(fit)
    per_sensor = _assemble(origins, directions, fits, conds, range_mm, data.poses)
    # Each beam alone first: a bad reading shows in its own beam's residual, before the joint fit
    # shares it out through the pose's common plane error.
    _check_result(per_sensor, limits)
    origins, directions, fits = _joint_refine(
        data, np.array(origins), np.array(directions), lw, fits, tracker
    )
    cal = _assemble(origins, directions, fits, conds, range_mm, data.poses)
    _check_result(cal, limits)
    return cal


def _assemble(origins, directions, fits, conds, range_mm, poses) -> Calibration:
    return Calibration(
        SensorArray(np.array(origins), np.array(directions), tuple(range_mm)),
        float(np.sqrt(np.mean([f.rms_mm**2 for f in fits]))),
        float(max(conds)),
        "lsq",
        poses,
        tuple(fits),
    )


def _check_design(data: PlaneData, limits: CalibrationLimitsConfig) -> None:
    """Refuse data that cannot determine the sensors before solving anything."""
    if data.poses < limits.min_poses:
        raise CalibrationRefused(
            f"too few poses: {data.poses} < {limits.min_poses} (plan 30 or more with `cellgate laser plan`)"
        )
    tilt = tilt_spread_deg(data.normals)
    if tilt[1] < limits.min_tilt_deg:
        what = "about any axis" if tilt[0] < limits.min_tilt_deg else "about a second axis"
        raise CalibrationRefused(
            f"too little tilt variation {what}: RMS spread {tilt[1]:.2f} deg < {limits.min_tilt_deg:g} deg"
        )
    spread = data.readings.max(axis=0) - data.readings.min(axis=0)
    i = int(np.argmin(spread))
    if spread[i] < limits.min_standoff_mm:
        raise CalibrationRefused(
            f"too little stand-off variation: sensor {i + 1} readings span {spread[i]:.2f} mm "
            f"< {limits.min_standoff_mm:g} mm"
        )


def _check_result(cal: Calibration, limits: CalibrationLimitsConfig) -> None:
    for i, f in enumerate(cal.fits):
        if f.rms_mm > limits.max_rms_mm:
            raise CalibrationRefused(
                f"inconsistent data: sensor {i + 1} plane residual RMS {f.rms_mm * 1000:.1f} um > "
                f"{limits.max_rms_mm * 1000:g} um (a wrong plane, a moved plate or a bad reading)"
            )
        if (
            f.direction_sigma_deg > limits.max_direction_sigma_deg
            or f.spot_sigma_mm > limits.max_spot_sigma_mm
        ):
            raise CalibrationRefused(
                f"sensor {i + 1} is poorly determined: predicted direction sigma"
                f" {f.direction_sigma_deg:.3f} deg,"
                f" spot sigma {f.spot_sigma_mm * 1000:.1f} um (limits {limits.max_direction_sigma_deg:g} deg,"
                f" {limits.max_spot_sigma_mm * 1000:g} um): add poses with more tilt"
            )


def tilt_spread_deg(normals) -> np.ndarray:
    """RMS angular spread of the plate normals about their mean, along two principal directions (deg)."""
    n = np.asarray(normals, float)
    n = n * np.where(n @ n[0] < 0, -1.0, 1.0)[:, None]  # a plane's normal sign is arbitrary
    m = n.mean(axis=0)
    m /= np.linalg.norm(m)
    t = n - np.outer(n @ m, m)
    s = np.linalg.svd(t, compute_uv=False)
    return np.degrees(np.arcsin(np.clip(s[:2] / math.sqrt(len(n)), 0.0, 1.0)))


@dataclass(frozen=True)
class TrackerError:
    """1-sigma errors: the tracker's plane distance (mm) and normal (deg, the tilt of the reported
    normal about a random in-plane axis through the plate's point on the tool axis), and a reading (mm)."""

    distance_mm: float = 0.005
    normal_deg: float = 0.005
    reading_mm: float = 0.001


def _pose_covariances(normals, d, spots, tracker: TrackerError) -> np.ndarray:
    """(poses, sensors, sensors) covariance of the plane equations' residuals at one pose.

    A tracker plane tilted by w (in-plane, about the point c where the tool axis meets the plate)
    and offset by e gives the equation of spot q the error w . (n x (q - c)) - e: common to all the
    beams of a pose, and growing with the spot's distance from c. The readings add their own noise.
    """
    c = np.zeros_like(normals)
    c[:, 2] = d / normals[:, 2]
    lever = np.cross(normals[:, None, :], spots - c[:, None, :])  # (poses, sensors, 3), already in-plane
    var_w = np.radians(tracker.normal_deg) ** 2 / 2.0  # per in-plane axis
    n_s = spots.shape[1]
    return (
        var_w * np.einsum("kia,kja->kij", lever, lever)
        + tracker.distance_mm**2 * np.ones((n_s, n_s))
        + tracker.reading_mm**2 * np.eye(n_s)
    )


def _joint_refine(data: PlaneData, origins, directions, lw, fits, tracker: TrackerError | None):
    """All beams at once, weighted by the per-pose covariance of the tracker's plane error
    (generalized least squares: the 4 equations of one pose share that plane's error)."""
    tracker = tracker or TrackerError()
    normals, d, readings = data.normals, data.d, data.readings
    n_s = readings.shape[1]
    l0 = readings.mean(axis=0)
    s0 = origins + l0[:, None] * directions
    bases = [_tangent_basis(u) for u in directions]

    def unpack(x):
        x = x.reshape(n_s, 5)
        u = np.stack([Rotation.from_rotvec(x[i, 3:] @ bases[i]).apply(directions[i]) for i in range(n_s)])
        return x[:, :3], u

    def spots_of(x):
        s, u = unpack(x)
        return s[None] + (readings - l0)[:, :, None] * u[None]

    spots = spots_of(np.hstack([s0, np.zeros((n_s, 2))]).ravel())
    whiten = np.linalg.inv(np.linalg.cholesky(_pose_covariances(normals, d, spots, tracker)))

    def residual(x):
        e = np.einsum("ka,kia->ki", normals, spots_of(x)) - d[:, None]
        return np.einsum("kij,kj->ki", whiten, e).ravel()

    x0 = np.hstack([s0, np.zeros((n_s, 2))]).ravel()
    sol = least_squares(residual, x0, method="lm", x_scale=np.tile([1, 1, 1, 1e-3, 1e-3], n_s))
    s, u = unpack(sol.x)
    raw = np.einsum("ka,kia->ki", normals, spots_of(sol.x)) - d[:, None]
    # Covariance from the weighted fit, scaled by the whitened residual when the data are noisier
    # than the error model says (never below the model).
    dof = max(sol.fun.size - sol.x.size, 1)
    scale = max(float(sol.fun @ sol.fun) / dof, 1.0)
    cov = scale * np.linalg.pinv(sol.jac.T @ sol.jac)
    new_fits = []
    for i in range(n_s):
        ci = cov[5 * i : 5 * i + 5, 5 * i : 5 * i + 5]
        du = np.stack([np.cross(b, u[i]) for b in bases[i]], axis=1)
        jq = np.hstack([np.eye(3), (lw[i] - l0[i]) * du])
        new_fits.append(
            SensorFit(
                rms_mm=float(np.sqrt(np.mean(raw[:, i] ** 2))),
                max_residual_mm=float(np.max(np.abs(raw[:, i]))),
                spot_sigma_mm=float(np.sqrt(np.trace(jq @ ci @ jq.T))),
                direction_sigma_deg=float(np.degrees(np.sqrt(ci[3, 3] + ci[4, 4]))),
                condition=fits[i].condition,
            )
        )
    return list(s - l0[:, None] * u), list(u), new_fits


def _design(normals, readings, l0) -> np.ndarray:
    return np.hstack([normals, (readings - l0)[:, None] * normals])


def _condition(normals, readings) -> float:
    """Condition number of the column-equilibrated design matrix [n_k, (l_k - mean l) n_k]."""
    a = _design(normals, readings, readings.mean())
    norms = np.linalg.norm(a, axis=0)
    if (norms < 1e-12).any():
        return math.inf
    return float(np.linalg.cond(a / norms))


def _tangent_basis(u: np.ndarray) -> np.ndarray:
    """Two unit vectors (2, 3) perpendicular to u and to each other."""
    _, _, vt = np.linalg.svd(u[None, :])
    return vt[1:]


def _fit_sensor(
    normals, d, readings, lw, cond, index, limits: CalibrationLimitsConfig
) -> tuple[np.ndarray, np.ndarray, SensorFit]:
    l0 = float(readings.mean())
    a = _design(normals, readings, l0)
    x_lin, *_ = np.linalg.lstsq(a, d, rcond=None)
    s0, v = x_lin[:3], x_lin[3:]
    norm_v = float(np.linalg.norm(v))
    if abs(norm_v - 1.0) > limits.max_norm_error:
        raise CalibrationRefused(
            f"inconsistent data: sensor {index + 1} linear solution has |u| = {norm_v:.3f}, expected 1 "
            "(readings and planes do not belong together, or too few poses)"
        )
    u0 = v / norm_v
    basis = _tangent_basis(u0)

    def direction(x):
        return Rotation.from_rotvec(x[3:] @ basis).apply(u0)

    def residual(x):
        return a[:, :3] @ x[:3] + (readings - l0) * (normals @ direction(x)) - d

    sol = least_squares(
        residual, np.concatenate([s0, np.zeros(2)]), method="lm", x_scale=[1, 1, 1, 1e-3, 1e-3]
    )
    s, u = sol.x[:3], direction(sol.x)
    r = sol.fun
    dof = max(len(d) - 5, 1)
    sigma2 = float(r @ r) / dof
    cov = sigma2 * np.linalg.pinv(sol.jac.T @ sol.jac)
    # Spot at the working reading: q = s + (lw - l0) u, and du/d(rotvec) = basis rows crossed with u.
    du = np.stack([np.cross(b, u) for b in basis], axis=1)
    jq = np.hstack([np.eye(3), (lw - l0) * du])
    fit = SensorFit(
        rms_mm=float(np.sqrt(np.mean(r * r))),
        max_residual_mm=float(np.max(np.abs(r))),
        spot_sigma_mm=float(np.sqrt(np.trace(jq @ cov @ jq.T))),
        direction_sigma_deg=float(np.degrees(np.sqrt(cov[3, 3] + cov[4, 4]))),
        condition=cond,
    )
    return s - l0 * u, u, fit


def _paper6(data: PlaneData, range_mm, lw) -> Calibration:
    if data.poses < 6:
        raise CalibrationRefused(f"too few poses: the paper's method needs 6, got {data.poses}")
    six = data.subset(slice(0, 6))
    origins, directions, fits, conds = [], [], [], []
    for i in range(six.readings.shape[1]):
        a = _design(six.normals, six.readings[:, i], 0.0)  # eq. 6: [a b c a*l b*l c*l]
        cond = _condition(six.normals, six.readings[:, i])
        if not math.isfinite(cond) or cond > 1e12:
            raise CalibrationRefused(f"sensor {i + 1}: the six poses give a singular system (eq. 6)")
        x = scipy.linalg.solve(a, six.d)
        origins.append(x[:3])
        directions.append(x[3:])
        conds.append(cond)
        fits.append(SensorFit(0.0, 0.0, math.nan, math.nan, cond))
    return Calibration(
        SensorArray(np.array(origins), np.array(directions), tuple(range_mm)),
        0.0,
        float(max(conds)),
        "paper6",
        6,
        tuple(fits),
    )


def predicted_sigmas(normals, readings, sigma_mm: float, working_readings) -> tuple[np.ndarray, np.ndarray]:
    """Predicted 1-sigma spot error (mm) and direction error (deg) per sensor for plane noise sigma_mm.

    From the linear model's covariance sigma^2 (A^T A)^-1, for planning poses before measuring them.
    """
    spots, dirs = [], []
    for i in range(readings.shape[1]):
        l0 = readings[:, i].mean()
        a = _design(normals, readings[:, i], l0)
        cov = sigma_mm**2 * np.linalg.pinv(a.T @ a)
        jq = np.hstack([np.eye(3), (working_readings[i] - l0) * np.eye(3)])
        spots.append(np.sqrt(np.trace(jq @ cov @ jq.T)))
        dirs.append(np.degrees(np.sqrt(max(np.trace(cov[3:, 3:]), 0.0))))
    return np.array(spots), np.array(dirs)


def load_calibration(path: str | Path) -> SensorArray:
    """The sensor array of a CAL.json; ValueError (one line) for a file that is not one."""
    try:
        obj = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read calibration: {getattr(exc, 'strerror', None) or exc}") from exc
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: calibration is not JSON: {exc}") from exc
    return calibration_from_json(obj, source=str(path))


def _is_number(v) -> bool:
    """A finite JSON number (true and false are not numbers here)."""
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def calibration_from_json(obj, source: str = "calibration") -> SensorArray:
    if not isinstance(obj, dict) or not isinstance(obj.get("sensors"), list):
        raise ValueError(f"{source}: expected an object with a 'sensors' list")
    sensors = obj["sensors"]
    if len(sensors) != 4:
        raise ValueError(f"{source}: expected 4 sensors, got {len(sensors)}")
    rows = {"origin_mm": [], "direction": []}
    for i, s in enumerate(sensors):
        for key, out in rows.items():
            v = s.get(key) if isinstance(s, dict) else None
            if not (isinstance(v, list) and len(v) == 3 and all(_is_number(c) for c in v)):
                raise ValueError(f"{source}: sensors[{i}].{key} must be 3 finite numbers")
            out.append(v)
    directions = np.array(rows["direction"], float)
    if (np.linalg.norm(directions, axis=1) < 0.5).any():
        raise ValueError(f"{source}: a sensor direction is (near) zero")
    rng = obj.get("range_mm", [80.0, 160.0])
    numbers = isinstance(rng, list) and len(rng) == 2 and all(_is_number(c) for c in rng)
    if not (numbers and 0 <= rng[0] < rng[1]):
        raise ValueError(f"{source}: range_mm must be [near, far], finite, 0 <= near < far")
    return SensorArray(np.array(rows["origin_mm"], float), directions, (float(rng[0]), float(rng[1])))
