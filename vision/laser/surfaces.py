"""Panel surfaces for the simulated sensors: quadrics at any pose, with holes and fastener heads.

A surface is the zero set of f(x) = x^T Q x + 2 b^T x + c in its own local frame, placed in the tool
frame by a rigid pose (R, t): x_tool = R x_local + t. The constructors put the local origin on the
surface with the local +Z the surface normal there, pointing to the side the tool is on; a positive
radius bulges toward the tool (an outer skin seen from outside).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

_FLIP = Rotation.from_euler("x", 180.0, degrees=True)


@dataclass(frozen=True)
class Feature:
    """A hole or a fastener head on the panel: a disc of `radius_mm` about `centre_local_mm`.

    height_mm: the head's height above the skin (kind "head", > 0 proud, < 0 recessed) or the depth
    the beam goes into a hole before it meets the other side (kind "hole"; None: no return at all).
    """

    centre_local_mm: tuple[float, float, float]
    radius_mm: float
    kind: str = "head"
    height_mm: float | None = 0.1


@dataclass(frozen=True)
class Surface:
    """Quadric f(x) = x^T Q x + 2 b^T x + c = 0 (local frame), placed at (R, t) in the tool frame."""

    Q: np.ndarray
    b: np.ndarray
    c: float
    rotation: Rotation = field(default_factory=Rotation.identity)
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    features: tuple[Feature, ...] = ()

    # -- constructors (local origin on the surface, local +Z = normal toward the tool) ------------
    @classmethod
    def plate(cls, **pose) -> Surface:
        return cls(np.zeros((3, 3)), np.array([0.0, 0.0, -0.5]), 0.0, **pose)

    @classmethod
    def sphere(cls, radius_mm: float, **pose) -> Surface:
        """Sphere of radius |R| tangent to the local XY plane at the origin (centre at (0, 0, -R))."""
        return cls(np.eye(3), np.array([0.0, 0.0, radius_mm]), 0.0, **pose)

    @classmethod
    def cylinder(cls, radius_mm: float, **pose) -> Surface:
        """Cylinder of radius |R| with its axis along local X, tangent to the local XY plane at the origin."""
        return cls(np.diag([0.0, 1.0, 1.0]), np.array([0.0, 0.0, radius_mm]), 0.0, **pose)

    @classmethod
    def quadric(cls, Q, b, c: float, **pose) -> Surface:
        """A general quadric; Q is symmetrized."""
        Q = np.asarray(Q, dtype=float)
        return cls(0.5 * (Q + Q.T), np.asarray(b, dtype=float), float(c), **pose)

    def placed(self, rotation: Rotation, translation) -> Surface:
        """The same surface (and features) at another pose in the tool frame."""
        return Surface(self.Q, self.b, self.c, rotation, np.asarray(translation, float), self.features)

    def with_features(self, *features: Feature) -> Surface:
        return Surface(self.Q, self.b, self.c, self.rotation, self.translation, tuple(features))

    # -- geometry in the tool frame ----------------------------------------------------------------
    def to_local(self, x) -> np.ndarray:
        return self.rotation.inv().apply(np.asarray(x, float) - self.translation)

    def intersect(self, origins, directions) -> np.ndarray:
        """Distance l >= 0 along each ray (..., 3) to its first hit of the surface; NaN for a miss."""
        p = self.to_local(origins)
        u = self.rotation.inv().apply(np.asarray(directions, float))
        qa = np.einsum("...i,ij,...j->...", u, self.Q, u)
        qb = np.einsum("...i,ij,...j->...", u, self.Q, p) + u @ self.b
        qc = np.einsum("...i,ij,...j->...", p, self.Q, p) + 2.0 * (p @ self.b) + self.c
        disc = qb * qb - qa * qc
        with np.errstate(invalid="ignore", divide="ignore"):
            root = np.sqrt(np.where(disc >= 0, disc, np.nan))
            # Stable roots of qa l^2 + 2 qb l + qc = 0; a (near-)flat quadric degenerates to -qc/(2 qb).
            lin = np.abs(qa) < 1e-12 * np.maximum(1.0, np.abs(qb))
            s = -qb - np.copysign(root, qb)
            r1 = np.where(lin, -0.5 * qc / qb, s / np.where(lin, 1.0, qa))
            r2 = np.where(lin, np.nan, qc / s)
        cands = np.stack([r1, r2], axis=-1)
        best = np.min(np.where(cands >= 0, cands, np.inf), axis=-1)
        return np.where(np.isfinite(best), best, np.nan)

    def normal_at(self, x) -> np.ndarray:
        """Unit surface normal(s) at tool-frame point(s) x, oriented toward the tool (n_z < 0)."""
        xl = self.to_local(x)
        g = self.rotation.apply(xl @ self.Q.T + self.b)
        g = g / np.linalg.norm(g, axis=-1, keepdims=True)
        return np.where(g[..., 2:3] > 0, -g, g)

    def drill_point(self) -> np.ndarray:
        """Where the tool axis (+Z_tool from the tool origin) meets the surface."""
        ez = np.array([0.0, 0.0, 1.0])
        return self.intersect(np.zeros(3), ez) * ez

    def feature_offsets(self, points) -> np.ndarray:
        """Reading change (mm, along the beam is approximated by along the normal) for spots on features.

        Returns NaN where a spot falls into a hole with no return, 0 off every feature.
        """
        local = self.to_local(points)
        out = np.zeros(local.shape[:-1])
        for f in self.features:
            inside = np.linalg.norm(local - np.asarray(f.centre_local_mm), axis=-1) <= f.radius_mm
            if f.kind == "hole":
                out = np.where(inside, np.nan if f.height_mm is None else f.height_mm, out)
            else:
                out = np.where(inside, -f.height_mm, out)
        return out


def facing_pose(standoff_mm: float, tilt_deg: float = 0.0, azimuth_deg: float = 0.0, offset_mm=(0.0, 0.0)):
    """Pose (R, t) that puts a surface's local origin on the tool axis at `standoff_mm`, tilted.

    The local +Z (normal) faces the tool (-Z_tool) and is then tilted by `tilt_deg` so that the
    surface's side toward `azimuth_deg` (from +X_tool about +Z_tool) comes nearer the tool.
    `offset_mm` shifts the origin in X, Y of the tool.
    """
    az = np.radians(azimuth_deg)
    axis = np.array([-np.sin(az), np.cos(az), 0.0])
    rot = Rotation.from_rotvec(np.radians(tilt_deg) * axis) * _FLIP
    return rot, np.array([offset_mm[0], offset_mm[1], standoff_mm])
