"""Online correction (docs/closed-loop.md, paper 000 eq. 13): from vision poses to a bounded transform nT.

Pure math: no Zenoh, no CAN, no clock. The daemon checks each measurement (`refusal`), turns it into
an observation of the nacelle (`observation`, with the target pose the plan commanded at the
image's stamp), fuses it in the job's `gateway.estimator.NacelleEstimator`, and asks
`next_correction` for the step that carries the running plan onto the estimate.

Frames and the math. Let A_T_B be the nacelle calibration (eq. 8) and C the composition of the
corrections applied so far (plan.correction), so the plan believes the nacelle is at C A_T_B. The
nacelle really is at A_T_B E (E estimated from all the job's images). The plan should believe
C* A_T_B = A_T_B E, so C* = A_T_B E A_T_B^-1 (`target_correction`), and the step applied on the
left of the rest of the path ({nA_i} = nT {(n-1)A_i}, eq. 13) is nT = C* C^-1. It turns the rest of
the path about the nacelle as a calibration error of yaw or pitch does (0.1 deg moves the end of
3 m by 5 mm).

Roll: a rotationally symmetric target gives no roll and the platform cannot make one; the
estimator's E has no roll, and the vision's roll (null) is never used.

A step goes out when it would move the path's end by at least threshold_mm or threshold_deg (so
an estimate that stands still never makes the loop hunt); it is scaled down along its screw motion
(about the current target) to max_step_mm / max_step_deg, and to what is left of max_total_mm /
max_total_deg of the composed correction (measured at the uncorrected current target).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from gateway.config import CellConfig
from gateway.config.correction import CorrectionConfig
from gateway.estimator import Observation, default_sigma, error_params
from gateway.trajectory import Plan
from gateway.trajectory.path import homogeneous, nacelle_transform, pose_transforms


@dataclass(frozen=True)
class Measurement:
    """A vision pose of the target in frame B: position (mm), engine-axis pitch and yaw (deg)."""

    stamp: float
    position_mm: tuple[float, float, float]
    pitch_deg: float
    yaw_deg: float
    valid: bool = True
    sigma: tuple[float, ...] | None = None
    """1-sigma of (x, y, z mm, pitch, yaw deg) as the vision service reported it, if it did."""

    @classmethod
    def from_message(cls, msg: dict[str, Any]) -> Measurement:
        """From a `cell/<id>/vision/pose` payload {stamp, position_mm, rpy_deg: [roll|null, p, y], valid}."""
        try:
            rpy = msg["rpy_deg"]
            position = tuple(float(v) for v in msg["position_mm"])
            if len(position) != 3 or len(rpy) != 3:
                raise ValueError("position_mm and rpy_deg must have 3 values each")
            sigma = msg.get("sigma")
            if sigma is not None:
                sigma = (*(float(v) for v in sigma["position_mm"]), *(float(v) for v in sigma["rpy_deg"][1:]))
                if len(sigma) != 5:
                    raise ValueError("sigma has position_mm (3) and rpy_deg (3, roll null)")
            return cls(
                stamp=float(msg["stamp"]),
                position_mm=position,
                pitch_deg=float(rpy[1]),
                yaw_deg=float(rpy[2]),
                valid=bool(msg.get("valid", True)),
                sigma=sigma,
            )
        except KeyError as exc:
            raise ValueError(f"vision pose message: missing key {exc.args[0]!r}") from exc
        except (TypeError, ValueError) as exc:
            raise ValueError(f"vision pose message: {exc}") from exc

    def axis(self) -> np.ndarray:
        """Engine axis d_m = RotZ(yaw) RotY(pitch) e_x in B (independent of roll)."""
        p, y = math.radians(self.pitch_deg), math.radians(self.yaw_deg)
        return np.array([math.cos(p) * math.cos(y), math.cos(p) * math.sin(y), -math.sin(p)])


def refusal(m: Measurement, now: float, cfg: CellConfig) -> str | None:
    """Why a measurement cannot be used at all (invalid, stale, from the future), or None."""
    c = cfg.correction
    values = (m.stamp, *m.position_mm, m.pitch_deg, m.yaw_deg)
    if not m.valid:
        return "invalid: the vision flagged the measurement as not valid"
    if not all(math.isfinite(v) for v in values):
        return "invalid: non-finite value in the measurement"
    age = now - m.stamp
    if age > c.max_age_s:
        return f"stale: stamp is {age:.3f} s old, beyond max_age_s = {c.max_age_s:g} s"
    if -age > c.max_future_s:
        return f"invalid: stamp is {-age:.3f} s in the future"
    return None


def observation(
    m: Measurement, A_p: np.ndarray, cfg: CellConfig, rate: np.ndarray | None = None
) -> Observation:
    """The estimator's observation of `m`, given the target pose A_p (4x4, frame A) the axes had at
    its stamp and, if known, the rate of change of the measured quantities there (per s, in z's
    units). Its sigma: the measurement's own (else the range model default_sigma), the model floor
    (correction.model_floor x default_sigma) and the stamp's uncertainty times the rate, in
    quadrature."""
    c = cfg.correction
    z = np.array([*m.position_mm, m.pitch_deg, m.yaw_deg], dtype=float)
    model = default_sigma(cfg.camera.distance_mm - z[0])
    own = np.asarray(m.sigma, dtype=float) if m.sigma is not None else model
    timing = np.abs(rate) * c.stamp_sigma_ms * 1e-3 if rate is not None else 0.0
    return Observation(m.stamp, A_p, z, np.sqrt(own**2 + (c.model_floor * model) ** 2 + timing**2))


def target_correction(E: np.ndarray, cfg: CellConfig) -> np.ndarray:
    """The total correction C (4x4, frame A) that carries the calibrated nacelle onto the estimated
    true one A_T_B E: C A_T_B = A_T_B E (it is what plan.correction should become)."""
    A_T_B = nacelle_transform(cfg)
    return A_T_B @ E @ np.linalg.inv(A_T_B)


def insignificance(x: np.ndarray, sigma: np.ndarray, applied: np.ndarray, cfg: CellConfig) -> str | None:
    """Why an estimate x (1-sigma `sigma`) is no reason to steer a plan that carries the correction
    `applied` (4x4, frame A): it lies within correction.significance sigmas of it in every
    parameter, so a step would chase noise; None when it is news."""
    A_T_B = nacelle_transform(cfg)
    carried = error_params(np.linalg.inv(A_T_B) @ applied @ A_T_B)
    z = float(np.max(np.abs(np.asarray(x) - carried) / np.asarray(sigma)))
    if z < cfg.correction.significance:
        return (
            f"not significant: the estimate lies {z:.1f} sigma from the applied correction "
            f"(< significance = {cfg.correction.significance:g})"
        )
    return None


def next_correction(C: np.ndarray, plan: Plan, index: int, cfg: CellConfig) -> tuple[np.ndarray | None, str]:
    """The step nT = C plan.correction^-1 that replan(plan, index, nT) should blend in, bounded by
    max_step and max_total about the target at `index`; None (with the reason) when it would move
    the path's end by less than threshold_mm and threshold_deg, or no authority is left."""
    c = cfg.correction
    nT = C @ np.linalg.inv(plan.correction)
    end = pose_transforms(plan.pose[-1])[:3, 3]
    mm, deg = step_size(nT, end)
    if mm < c.threshold_mm and deg < c.threshold_deg:
        return None, (
            f"below threshold: the path's end would move {mm:.3f} mm < {c.threshold_mm:g} mm "
            f"and {deg:.4f} deg < {c.threshold_deg:g} deg"
        )
    centre = pose_transforms(plan.pose[index])[:3, 3]
    nT, notes = _bounded(nT, centre, plan.correction, c)
    if nT is None:
        return None, f"exhausted: {notes}"
    return nT, "accepted" + (f", {notes}" if notes else "")


def step_size(T: np.ndarray, point: np.ndarray) -> tuple[float, float]:
    """Size of a rigid transform: how far it moves `point` (mm) and its rotation angle (deg)."""
    moved = float(np.linalg.norm(T[:3, :3] @ point + T[:3, 3] - point))
    return moved, float(np.degrees(np.linalg.norm(Rotation.from_matrix(T[:3, :3]).as_rotvec())))


def scaled(T: np.ndarray, point: np.ndarray, f: float) -> np.ndarray:
    """The fraction f of T along its motion about `point`: rotation R^f about it, f of its displacement."""
    rotation = Rotation.from_rotvec(f * Rotation.from_matrix(T[:3, :3]).as_rotvec())
    target = point + f * (T[:3, :3] @ point + T[:3, 3] - point)
    return homogeneous(rotation, target - rotation.apply(point))


def _bounded(
    nT: np.ndarray, centre: np.ndarray, total: np.ndarray, c: CorrectionConfig
) -> tuple[np.ndarray | None, str]:
    """nT scaled to the per-step bounds and to what the total bounds leave; None if nothing is left."""
    notes = []
    mm, deg = step_size(nT, centre)
    f = min(1.0, c.max_step_mm / mm if mm > 0 else 1.0, c.max_step_deg / deg if deg > 0 else 1.0)
    if f < 1.0:
        notes.append(f"clipped to {f:.3f} of the step by max_step_mm/max_step_deg")
        nT = scaled(nT, centre, f)
    origin = np.linalg.inv(total)[:3, :3] @ centre + np.linalg.inv(total)[:3, 3]

    def within(g: float) -> bool:
        mm_t, deg_t = step_size(scaled(nT, centre, g) @ total, origin)
        return mm_t <= c.max_total_mm + 1e-9 and deg_t <= c.max_total_deg + 1e-9

    if within(1.0):
        return nT, ", ".join(notes)
    if not within(0.0):
        return None, "the correction so far already exceeds max_total_mm/max_total_deg"
    low, high = 0.0, 1.0
    for _ in range(30):  # the composed size grows with g along the screw: bisection
        mid = 0.5 * (low + high)
        low, high = (mid, high) if within(mid) else (low, mid)
    if low < 1e-3:
        return None, "no correction authority left within max_total_mm/max_total_deg"
    notes.append(f"clipped to {low:.3f} of the step by max_total_mm/max_total_deg")
    return scaled(nT, centre, low), ", ".join(notes)
