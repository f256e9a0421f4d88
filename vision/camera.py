"""Pinhole camera on the nacelle axis, and the pose conventions of docs/vision.md.

Frame B is the nacelle frame (X_B on the nacelle axis). The camera sits at x = distance_mm on X_B
looking along -X_B, with OpenCV camera axes x_cam = +Y_B, y_cam = -Z_B, z_cam = -X_B. The target's
rings lie in the Y-Z plane of the target frame and face its +X axis (toward the camera).

A target pose in frame B is (position p_B in mm, rotation R_BT); orientation is reported as
roll, pitch, yaw in degrees with R = RotZ(yaw) RotY(pitch) RotX(roll), i.e. scipy
`Rotation.from_euler('xyz', [roll, pitch, yaw], degrees=True)`. Roll about the target's own axis is
invisible to a rotationally symmetric target, so poses built from measurements carry roll = 0 and
the reported roll is None.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from gateway.config import CellConfig

# Rows: the camera axes expressed in frame B (x_cam = +Y_B, y_cam = -Z_B, z_cam = -X_B).
R_CB = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class Camera:
    """Intrinsics (pixels), optional OpenCV distortion [k1, k2, p1, p2, k3, ...] and the mount."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distance_mm: float
    distortion: tuple[float, ...] | None = None

    @classmethod
    def from_config(cls, cfg: CellConfig) -> Camera:
        c = cfg.camera
        dist = tuple(c.distortion) if c.distortion and any(c.distortion) else None
        return cls(c.fx, c.fy, c.cx, c.cy, c.width, c.height, c.distance_mm, dist)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def centre_B(self) -> np.ndarray:
        """Camera centre in frame B, mm."""
        return np.array([self.distance_mm, 0.0, 0.0])

    def scaled(self, factor: float) -> Camera:
        """The same camera at another resolution (pixel sizes multiplied by 1/factor)."""
        return Camera(
            self.fx * factor,
            self.fy * factor,
            (self.cx + 0.5) * factor - 0.5,
            (self.cy + 0.5) * factor - 0.5,
            round(self.width * factor),
            round(self.height * factor),
            self.distance_mm,
            self.distortion,
        )

    # --- projection -----------------------------------------------------------------------------
    def distort(self, xn: np.ndarray) -> np.ndarray:
        """Normalized image coordinates (..., 2) through the OpenCV distortion model (identity if none)."""
        if self.distortion is None:
            return xn
        k = list(self.distortion) + [0.0] * (5 - len(self.distortion))
        k1, k2, p1, p2, k3 = k[:5]
        x, y = xn[..., 0], xn[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def project(self, P_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates (..., 2) of points (..., 3) in the camera frame (eq. 10, plus distortion)."""
        xn = P_cam[..., :2] / P_cam[..., 2:3]
        xd = self.distort(xn)
        return np.stack([self.fx * xd[..., 0] + self.cx, self.fy * xd[..., 1] + self.cy], axis=-1)

    def undistort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) with the lens distortion removed (ideal pinhole pixels); identity if none."""
        if self.distortion is None:
            return uv
        import cv2

        pts = cv2.undistortPoints(
            np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2),
            self.K,
            np.array(self.distortion),
            P=self.K,
        )
        return pts.reshape(-1, 2)


@dataclass(frozen=True)
class PlanePose:
    """The target plane in the camera frame: centre X0 (mm), unit normal n toward the camera,
    and in-plane axes e1, e2 (the target's +Y and +Z), all camera-frame vectors."""

    X0: np.ndarray
    n: np.ndarray
    e1: np.ndarray
    e2: np.ndarray

    def points(self, rho: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) at polar coordinates (rho mm, phi rad) on the target."""
        a = rho * np.cos(phi)
        b = rho * np.sin(phi)
        return np.stack([self.X0[i] + a * self.e1[i] + b * self.e2[i] for i in range(3)], axis=-1)


def pose_to_plane(position_B: np.ndarray, R_BT: np.ndarray, cam: Camera) -> PlanePose:
    """Target pose in frame B -> target plane in the camera frame."""
    R_CT = R_CB @ R_BT
    X0 = R_CB @ (np.asarray(position_B, float) - cam.centre_B)
    return PlanePose(X0, R_CT[:, 0], R_CT[:, 1], R_CT[:, 2])


def axis_to_rotation(axis_B: np.ndarray) -> np.ndarray:
    """Rotation with roll = 0 whose +X is the given axis direction (frame B)."""
    a = np.asarray(axis_B, float) / np.linalg.norm(axis_B)
    pitch = np.arctan2(-a[2], np.hypot(a[0], a[1]))
    yaw = np.arctan2(a[1], a[0])
    return Rotation.from_euler("xyz", [0.0, pitch, yaw]).as_matrix()


def plane_from_centre_normal(X0: np.ndarray, n_cam: np.ndarray) -> PlanePose:
    """Plane pose from a camera-frame centre and normal; the unobservable roll is set to 0."""
    n = np.asarray(n_cam, float) / np.linalg.norm(n_cam)
    R_CT = R_CB @ axis_to_rotation(R_CB.T @ n)
    return PlanePose(np.asarray(X0, float), R_CT[:, 0], R_CT[:, 1], R_CT[:, 2])


def plane_to_pose_B(plane: PlanePose, cam: Camera) -> tuple[np.ndarray, float, float]:
    """Target position in frame B (mm) and its axis direction as (pitch, yaw) in degrees."""
    position = R_CB.T @ plane.X0 + cam.centre_B
    a = R_CB.T @ plane.n
    pitch = float(np.degrees(np.arctan2(-a[2], np.hypot(a[0], a[1]))))
    yaw = float(np.degrees(np.arctan2(a[1], a[0])))
    return position, pitch, yaw


def rotation_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = RotZ(yaw) RotY(pitch) RotX(roll), degrees (docs/vision.md)."""
    return Rotation.from_euler("xyz", [roll, pitch, yaw], degrees=True).as_matrix()


def axis_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two directions, degrees (the tilt error metric)."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b))))
