"""Online correction (docs/trajectory.md, paper 000 eq. 13): from a vision pose to a bounded transform nT.

Pure math: no Zenoh, no CAN, no clock. The daemon hands in a measurement, the running plan, the
time at which that plan's sample 0 was commanded, and the current time; it gets back a Decision
(accepted with the 4x4 transform nT to pass to gateway.trajectory.replan, or rejected with a reason).

Frames and the math. Let A_T_B be the nacelle calibration (eq. 8) and C the composition of the
corrections applied so far (plan.correction), so the plan believes the nacelle is at N = C A_T_B.
At the image's stamp the plan commanded the target pose A_p (interpolated in the plan's time history
at the stamp, not at the arrival: the image shows where the target was then). In the believed
nacelle frame that pose is B_p = N^-1 A_p: where the standard path wants the target. The camera
measures the target in the true nacelle frame, B_m = N_true^-1 A_p, so N_true = A_p B_m^-1, and the
correction that carries the believed nacelle onto the true one, applied on the left of the rest of
the path ({nA_i} = nT {(n-1)A_i}, eq. 13), is

    nT = N_true N^-1 = A_p B_m^-1 B_p A_p^-1.

It moves the current target by the measured position deviation and turns the rest of the path about
the current target by the measured axis deviation, so the far end of the path moves most, as a
calibration error of the nacelle's yaw or pitch does (0.1 deg moves the end of 3 m by 5 mm).

Roll: a rotationally symmetric target gives no roll and the platform cannot make one. B_m's
orientation is therefore the planned one B_p turned by the smallest rotation that takes the planned
engine axis d_p = R_p e_x onto the measured one d_m = RotZ(yaw) RotY(pitch) e_x (which roll does not
change): only the axis direction is corrected, and the vision's roll (null) is never used.

Deviation epsilon: |p_m - p_p| (mm, in B) and the angle between d_m and d_p (deg). Decisions, in
order: invalid (flagged or non-finite), stale (stamp older than max_age_s), from the future (beyond
max_future_s), before the current plan (taken before the last replan), while a previous correction
is still blending in, implausible jump (beyond max_jump_mm / max_jump_deg), inconsistent (the
nacelle pose it implies, N_true, differs from one implied by the agree_count - 1 measurements before
it by more than agree_mm / agree_deg at the current target, or there are not that many yet: the
nacelle does not move, so good measurements agree, and a wrong detection is never applied), below
threshold (both under threshold_mm and threshold_deg). Otherwise nT is accepted, scaled down along
its screw motion (about the current target) to max_step_mm / max_step_deg, and to what is left of
max_total_mm / max_total_deg of the composed correction (measured at the uncorrected current target).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from gateway.config import CellConfig
from gateway.config.correction import CorrectionConfig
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

    @classmethod
    def from_message(cls, msg: dict[str, Any]) -> Measurement:
        """From a `cell/<id>/vision/pose` payload {stamp, position_mm, rpy_deg: [roll|null, p, y], valid}."""
        try:
            rpy = msg["rpy_deg"]
            position = tuple(float(v) for v in msg["position_mm"])
            if len(position) != 3 or len(rpy) != 3:
                raise ValueError("position_mm and rpy_deg must have 3 values each")
            return cls(
                stamp=float(msg["stamp"]),
                position_mm=position,
                pitch_deg=float(rpy[1]),
                yaw_deg=float(rpy[2]),
                valid=bool(msg.get("valid", True)),
            )
        except KeyError as exc:
            raise ValueError(f"vision pose message: missing key {exc.args[0]!r}") from exc
        except (TypeError, ValueError) as exc:
            raise ValueError(f"vision pose message: {exc}") from exc

    def axis(self) -> np.ndarray:
        """Engine axis d_m = RotZ(yaw) RotY(pitch) e_x in B (independent of roll)."""
        p, y = math.radians(self.pitch_deg), math.radians(self.yaw_deg)
        return np.array([math.cos(p) * math.cos(y), math.cos(p) * math.sin(y), -math.sin(p)])


@dataclass(frozen=True)
class Decision:
    """What to do with one measurement.

    accepted: apply `correction` (4x4, frame A) with replan(plan, index_now, correction).
    reason: "accepted", "accepted, clipped to ..." or why it was rejected (one line, for the log).
    deviation_mm, deviation_deg: epsilon at the stamp (NaN if not computed).
    index: plan sample at the stamp (None if not computed).
    nacelle: the true nacelle pose N_true (4x4, frame A) this measurement implies (None if not
      computed): pass it in `previous` with the next measurements.
    """

    accepted: bool
    reason: str
    correction: np.ndarray | None = None
    deviation_mm: float = math.nan
    deviation_deg: float = math.nan
    index: int | None = None
    nacelle: np.ndarray | None = None


def evaluate(
    measurement: Measurement,
    plan: Plan,
    plan_start: float,
    now: float,
    cfg: CellConfig,
    previous: Sequence[np.ndarray] = (),
) -> Decision:
    """Decide on one measurement and compute the bounded correction (see the module docstring).

    plan_start: the time (same clock as the stamps) at which plan sample 0 was commanded.
    now: the current time on that clock.
    previous: N_true implied by the measurements before this one (their Decision.nacelle), newest
      last; the newest correction.agree_count - 1 of them are checked.
    """
    c = cfg.correction
    m = measurement
    values = (m.stamp, *m.position_mm, m.pitch_deg, m.yaw_deg)
    if not m.valid:
        return Decision(False, "invalid: the vision flagged the measurement as not valid")
    if not all(math.isfinite(v) for v in values):
        return Decision(False, "invalid: non-finite value in the measurement")
    age = now - m.stamp
    if age > c.max_age_s:
        return Decision(False, f"stale: stamp is {age:.3f} s old, beyond max_age_s = {c.max_age_s:g} s")
    if -age > c.max_future_s:
        return Decision(False, f"invalid: stamp is {-age:.3f} s in the future")
    t_plan = m.stamp - plan_start
    if t_plan < 0.0:
        return Decision(False, f"stale: stamp is {-t_plan:.3f} s before the current plan began")
    index = plan.index_at(t_plan)
    A_p = pose_transforms(plan.pose_at(t_plan))
    believed = plan.correction @ nacelle_transform(cfg)
    B_p = np.linalg.inv(believed) @ A_p
    d_p, d_m = B_p[:3, 0], m.axis()
    dev_mm = float(np.linalg.norm(np.asarray(m.position_mm) - B_p[:3, 3]))
    dev_deg = math.degrees(math.atan2(np.linalg.norm(np.cross(d_p, d_m)), float(d_p @ d_m)))
    B_m = homogeneous(_swing(d_p, d_m) * Rotation.from_matrix(B_p[:3, :3]), m.position_mm)
    N_true = A_p @ np.linalg.inv(B_m)
    seen = {"deviation_mm": dev_mm, "deviation_deg": dev_deg, "index": index, "nacelle": N_true}
    if index < plan.settled_index:
        return Decision(
            False,
            f"busy: the previous correction blends in until t = {plan.t[plan.settled_index]:.3f} s",
            **seen,
        )
    if dev_mm > c.max_jump_mm or dev_deg > c.max_jump_deg:
        return Decision(
            False,
            f"implausible: deviation {dev_mm:.3f} mm / {dev_deg:.4f} deg is beyond "
            f"max_jump_mm = {c.max_jump_mm:g} / max_jump_deg = {c.max_jump_deg:g}",
            **seen,
        )
    centre = A_p[:3, 3]
    wanted = c.agree_count - 1
    if len(previous) < wanted:
        return Decision(
            False,
            f"inconsistent: {len(previous)} earlier measurement(s) to agree with, "
            f"agree_count = {c.agree_count}",
            **seen,
        )
    for k, other in enumerate(reversed(previous[len(previous) - wanted :]), 1):
        apart_mm, apart_deg = step_size(N_true @ np.linalg.inv(other), centre)
        if apart_mm > c.agree_mm or apart_deg > c.agree_deg:
            return Decision(
                False,
                f"inconsistent: {apart_mm:.3f} mm / {apart_deg:.4f} deg from the measurement {k} before, "
                f"beyond agree_mm = {c.agree_mm:g} / agree_deg = {c.agree_deg:g}",
                **seen,
            )
    if dev_mm < c.threshold_mm and dev_deg < c.threshold_deg:
        return Decision(
            False,
            f"below threshold: {dev_mm:.3f} mm < {c.threshold_mm:g} mm "
            f"and {dev_deg:.4f} deg < {c.threshold_deg:g} deg",
            **seen,
        )
    nT = N_true @ B_p @ np.linalg.inv(A_p)
    nT, notes = _bounded(nT, centre, plan.correction, c)
    if nT is None:
        return Decision(False, f"exhausted: {notes}", **seen)
    return Decision(True, "accepted" + (f", {notes}" if notes else ""), nT, **seen)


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


def _swing(a: np.ndarray, b: np.ndarray) -> Rotation:
    """The smallest rotation taking unit vector a onto unit vector b (no twist about them)."""
    axis = np.cross(a, b)
    s, cos = float(np.linalg.norm(axis)), float(a @ b)
    if s < 1e-15:
        return Rotation.identity()
    return Rotation.from_rotvec(axis / s * math.atan2(s, cos))
