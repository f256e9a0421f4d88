"""Forward and inverse kinematics of the 5-axis pose platform (BRIEF section 2).

    T_A(target) = Trans(qX, qY, z) * RotY(theta) * RotZ(psi) * Trans(t)

A *pose* is an array (..., 5): target centre x, y, z in frame A (mm), pitch theta and yaw psi
(degrees). An *axis vector* is an array (..., 5) in AXIS_NAMES order: X, Y, B1, B2 (mm), C (deg).
Every function takes one pose (shape (5,)) or many (shape (N, 5)) alike.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from gateway.config import CellConfig

from .errors import KinematicsError, WorkspaceError
from .lift import ScissorLift
from .limits import JointSpace

POSE_FIELDS = ("x_mm", "y_mm", "z_mm", "pitch_deg", "yaw_deg")
_PITCH_LIMIT_DEG = 89.0


class PosePlatform:
    """The platform's kinematics model: a forward/inverse pair, with the joint limits beside it."""

    def __init__(self, lift: ScissorLift, tool_offset_mm, joints: JointSpace):
        self.lift = lift
        self.t = np.asarray(tool_offset_mm, dtype=float)
        self.joints = joints

    @classmethod
    def from_config(cls, cfg: CellConfig) -> PosePlatform:
        k = cfg.kinematics
        return cls(ScissorLift(k.L_mm, k.B0_mm, k.S_mm), k.tool_offset_mm, JointSpace(cfg.axes))

    # -- the pair -------------------------------------------------------------------------------
    def inverse(self, pose, check_limits: bool = True) -> np.ndarray:
        """Axis vector(s) that put the target at `pose`; raises KinematicsError if it cannot."""
        pose = _finite(pose, "pose")
        pitch = pose[..., 3]
        if (np.abs(pitch) > _PITCH_LIMIT_DEG).any():
            i = _first(np.abs(pitch) > _PITCH_LIMIT_DEG)
            raise WorkspaceError(
                f"pitch {float(pitch.flat[i or 0]):.4f} deg is beyond +-{_PITCH_LIMIT_DEG} deg",
                axis="B1",
                index=i,
            )
        angles = np.radians(pose[..., 3:5])
        theta = angles[..., 0]
        rt = self._rotated_offset(np.cos(angles), np.sin(angles))
        q = np.empty_like(pose)
        q[..., 0] = pose[..., 0] - rt[0]
        q[..., 1] = pose[..., 1] - rt[1]
        q[..., 2:4] = self.lift.sliders(self.lift.supports(pose[..., 2] - rt[2], theta))
        q[..., 4] = pose[..., 4]
        if check_limits:
            self.joints.check(q)
        return q

    def forward(self, q, check_limits: bool = False) -> np.ndarray:
        """Pose(s) of the target for axis vector(s) `q`."""
        q = _finite(q, "axis vector")
        if check_limits:
            self.joints.check(q)
        z12 = self.lift.heights(q[..., 2:4])
        theta = self.lift.pitch(z12[..., 0], z12[..., 1])
        angles = np.stack([theta, np.radians(q[..., 4])], axis=-1)
        rt = self._rotated_offset(np.cos(angles), np.sin(angles))
        pose = np.empty_like(q)
        pose[..., 0] = q[..., 0] + rt[0]
        pose[..., 1] = q[..., 1] + rt[1]
        pose[..., 2] = 0.5 * (z12[..., 0] + z12[..., 1]) + rt[2]
        pose[..., 3] = np.degrees(theta)
        pose[..., 4] = q[..., 4]
        return pose

    def inverse_counts(self, pose) -> np.ndarray:
        """Integer encoder counts (..., 5) for pose(s), limits checked."""
        return self.joints.to_counts(self.inverse(pose))

    def forward_counts(self, counts) -> np.ndarray:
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
        platform = Rotation.from_euler(
            "ZY", np.stack([np.zeros_like(pitch), pitch], axis=-1)
        ) * Rotation.from_euler("z", yaw)
        leftover = (platform.inv() * rotation).as_rotvec()
        roll = leftover[..., 0]
        return np.degrees(pitch), np.degrees(yaw), np.degrees(roll)

    @staticmethod
    def rotation(pose) -> Rotation:
        """Orientation RotY(theta) * RotZ(psi) of the target frame for pose(s)."""
        pose = np.asarray(pose, dtype=float)
        return Rotation.from_euler("y", pose[..., 3], degrees=True) * Rotation.from_euler(
            "z", pose[..., 4], degrees=True
        )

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
        dox = (-(-st * a + ct * tz) * deg, -(ct * -b) * deg)
        doy = (np.zeros_like(th), -a * deg)
        doz = ((ct * a + st * tz) * deg, -(st * b) * deg)
        z12 = self.lift.supports(z - (-st * a + ct * tz), th)
        g1, g2 = np.moveaxis(self.lift.dslider_dz(z12), -1, 0)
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

    def _rotated_offset(self, cos, sin) -> np.ndarray:
        """RotY(theta) * RotZ(psi) * t as (x, y, z), from cos and sin of (..., [theta, psi])."""
        tx, ty, tz = self.t
        ct, cp = cos[..., 0], cos[..., 1]
        st, sp = sin[..., 0], sin[..., 1]
        a = cp * tx - sp * ty
        return ct * a + st * tz, sp * tx + cp * ty, ct * tz - st * a


def _finite(values, what: str) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.shape[-1:] != (5,):
        raise KinematicsError(f"{what} must have 5 components, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        i = _first(~np.isfinite(arr).all(axis=-1))
        raise KinematicsError(f"{what} contains NaN or infinity", index=i)
    return arr


def _first(mask: np.ndarray) -> int | None:
    return int(np.flatnonzero(mask)[0]) if mask.ndim else None
