"""Forward and inverse kinematics of the 5-axis pose platform (docs/conventions.md).

    T_A(target) = Trans(qX, qY, z) * RotY(theta) * RotZ(psi) * Trans(t)

A *pose* is an array (..., 5): target centre x, y, z in frame A (mm), pitch theta and yaw psi
(degrees). An *axis vector* is an array (..., 5) in AXIS_NAMES order: X, Y, B1, B2 (mm), C (deg).
Every method takes one pose (shape (5,)) or many (shape (N, 5)) alike; one pose runs on `math`,
many on numpy, through the same formulas (see ops.py).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from gateway.config import CellConfig

from .errors import KinematicsError, WorkspaceError
from .lift import ScissorLift
from .limits import JointSpace
from .ops import SCALAR, VECTOR, any_true, first_true, pick

POSE_FIELDS = ("x_mm", "y_mm", "z_mm", "pitch_deg", "yaw_deg")
PITCH_LIMIT_DEG = 89.0
"""tan(theta) in the support heights: beyond this the model is meaningless for a real platform."""


class PosePlatform:
    """The platform's kinematics model: a forward/inverse pair, with the joint limits beside it."""

    def __init__(self, lift: ScissorLift, tool_offset_mm, joints: JointSpace):
        self.lift = lift
        self.t = tuple(float(v) for v in tool_offset_mm)
        self.joints = joints

    @classmethod
    def from_config(cls, cfg: CellConfig) -> PosePlatform:
        k = cfg.kinematics
        return cls(ScissorLift(k.L_mm, k.B0_mm, k.S_mm), k.tool_offset_mm, JointSpace(cfg.axes))

    # -- the pair -------------------------------------------------------------------------------
    def inverse(self, pose, check_limits: bool = True) -> np.ndarray:
        """Axis vector(s) that put the target at `pose`; raises KinematicsError if it cannot."""
        pose = _finite(pose, "pose")
        cols, ops = _columns(pose)
        x, y, z, pitch, yaw = cols
        steep = abs(pitch) > PITCH_LIMIT_DEG
        if any_true(steep):
            i = first_true(steep)
            raise WorkspaceError(
                f"pitch {pick(pitch, i):.4f} deg is beyond +-{PITCH_LIMIT_DEG} deg", axis="B1", index=i
            )
        theta = ops.radians(pitch)
        rx, ry, rz = self._rotated_offset(theta, ops.radians(yaw), ops)
        z1, z2 = self.lift.supports(z - rz, theta, ops)
        q = _assemble(
            pose, (x - rx, y - ry, self.lift.slider(z1, "B1", ops), self.lift.slider(z2, "B2", ops), yaw)
        )
        if check_limits:
            self.joints.check(q)
        return q

    def forward(self, q, check_limits: bool = False) -> np.ndarray:
        """Pose(s) of the target for axis vector(s) `q`."""
        q = _finite(q, "axis vector")
        if check_limits:
            self.joints.check(q)
        cols, ops = _columns(q)
        qx, qy, b1, b2, c = cols
        z1 = self.lift.height(b1, "B1", ops)
        z2 = self.lift.height(b2, "B2", ops)
        theta = self.lift.pitch(z1, z2, ops)
        rx, ry, rz = self._rotated_offset(theta, ops.radians(c), ops)
        return _assemble(q, (qx + rx, qy + ry, 0.5 * (z1 + z2) + rz, ops.degrees(theta), c))

    def inverse_counts(self, pose) -> np.ndarray:
        """Integer encoder counts (..., 5) for pose(s), limits checked."""
        return self.joints.to_counts(self.inverse(pose))

    def forward_counts(self, counts) -> np.ndarray:
        """Pose(s) for integer encoder counts (..., 5)."""
        return self.forward(self.joints.from_counts(counts))

    # -- orientation ----------------------------------------------------------------------------
    @staticmethod
    def pitch_yaw_from_rotation(rotation: Rotation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Platform pitch and yaw (deg) that meet a planned orientation's engine axis d = R e_x.

        The platform has no roll: sin(psi) = d_y, tan(theta) = -d_z / d_x. The third value is the
        leftover roll about the engine axis (deg) that the platform cannot produce; callers report it.
        """
        m = rotation.as_matrix()
        d = m[..., :, 0]
        yaw = np.arcsin(np.clip(d[..., 1], -1.0, 1.0))
        pitch = np.arctan2(-d[..., 2], d[..., 0])
        platform = _about(_Y, pitch) * _about(_Z, yaw)
        roll = (platform.inv() * rotation).as_rotvec()[..., 0]
        return np.degrees(pitch), np.degrees(yaw), np.degrees(roll)

    @staticmethod
    def rotation(pose) -> Rotation:
        """Orientation RotY(theta) * RotZ(psi) of the target frame for pose(s)."""
        pose = np.asarray(pose, dtype=float)
        return _about(_Y, np.radians(pose[..., 3])) * _about(_Z, np.radians(pose[..., 4]))

    # -- conditioning ---------------------------------------------------------------------------
    def jacobian(self, pose) -> np.ndarray:
        """d(axes)/d(pose) (..., 5, 5), rows X, Y, B1, B2, C, columns x, y, z (mm), pitch, yaw (deg)."""
        pose = _finite(pose, "pose")
        z = pose[..., 2]
        th, ps = np.radians(pose[..., 3]), np.radians(pose[..., 4])
        ct, st, cp, sp = np.cos(th), np.sin(th), np.cos(ps), np.sin(ps)
        tx, ty, tz = self.t
        a = cp * tx - sp * ty  # x of RotZ(psi) t
        b = sp * tx + cp * ty  # y of RotZ(psi) t
        deg = np.pi / 180.0
        # Platform origin o = p - RotY(theta) RotZ(psi) t: its derivatives in theta and psi.
        dox = ((st * a - ct * tz) * deg, ct * b * deg)
        doy = (np.zeros_like(th), -a * deg)
        doz = ((ct * a + st * tz) * deg, -st * b * deg)
        z1, z2 = self.lift.supports(z - (ct * tz - st * a), th)
        g1, g2 = self.lift.dslider_dz(z1), self.lift.dslider_dz(z2)
        dtan = 0.5 * self.lift.S / ct**2 * deg
        one, zero = np.ones_like(th), np.zeros_like(th)
        rows = [
            [one, zero, zero, dox[0], dox[1]],
            [zero, one, zero, doy[0], doy[1]],
            [zero, zero, g1, g1 * (doz[0] + dtan), g1 * doz[1]],
            [zero, zero, g2, g2 * (doz[0] - dtan), g2 * doz[1]],
            [zero, zero, zero, zero, one],
        ]
        return np.moveaxis(np.array(rows, dtype=float), (0, 1), (-2, -1))

    def condition(self, pose) -> np.ndarray:
        """2-norm condition number of the Jacobian (in mm and degrees); large means near-singular."""
        return np.linalg.cond(self.jacobian(pose))

    def _rotated_offset(self, theta, psi, ops):
        """RotY(theta) * RotZ(psi) * t as (x, y, z)."""
        tx, ty, tz = self.t
        ct, st, cp, sp = ops.cos(theta), ops.sin(theta), ops.cos(psi), ops.sin(psi)
        a = cp * tx - sp * ty
        return ct * a + st * tz, sp * tx + cp * ty, ct * tz - st * a


_Y = np.array([0.0, 1.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])


def _about(axis: np.ndarray, angle_rad) -> Rotation:
    """Rotation(s) by angle(s) about a fixed axis: one for a scalar angle, N for an (N,) array."""
    return Rotation.from_rotvec(np.asarray(angle_rad, dtype=float)[..., None] * axis)


def _columns(arr: np.ndarray):
    """The five components of a (5,) array as floats (math path) or of (..., 5) as arrays (numpy path)."""
    if arr.ndim == 1:
        return arr.tolist(), SCALAR
    return [arr[..., k] for k in range(5)], VECTOR


def _assemble(like: np.ndarray, cols) -> np.ndarray:
    if like.ndim == 1:
        return np.array(cols, dtype=float)
    out = np.empty_like(like)
    for k, col in enumerate(cols):
        out[..., k] = col
    return out


def _finite(values, what: str) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim == 0 or arr.shape[-1] != 5:
        raise KinematicsError(f"{what} must have 5 components, got shape {arr.shape}")
    finite = np.isfinite(arr)
    if not finite.all():
        raise KinematicsError(f"{what} contains NaN or infinity", index=first_true(~finite.all(axis=-1)))
    return arr
