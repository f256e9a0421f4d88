"""The standard path in the nacelle frame B, and the homogeneous transforms that carry it into A.

Path file (CSV, UTF-8, a regular file of at most MAX_PATH_BYTES unless told otherwise): optional
`#` comment lines, then a header naming exactly the columns `x_mm,z_mm,alpha_deg` (any order), then
one row per path point. An error names the file, the line number and the problem, never the content
of a line (a path file named by a caller may be any file). Each row is the target-centre pose

    B_i = [R_Y(alpha_i), (x_i, 0, z_i)]                                   (paper 000, eq. 7)

in frame B (X_B on the nacelle axis, Y_B horizontal). x must increase strictly from row to row: the
engine advances into the nacelle, and a path that goes back or repeats a point is an error.

In frame A the path is A_i = A_T_B * B_i (eq. 9) with A_T_B = [R_Z(beta), (x, y, z)] (eq. 8). A
planned orientation becomes the platform's pitch and yaw by matching the engine axis d = R e_x
(PosePlatform.pitch_yaw_from_rotation); the roll the platform cannot make is returned beside it.
"""

from __future__ import annotations

import csv
import io
import os
import stat
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from gateway.config import CellConfig
from gateway.kinematics import PosePlatform

from .errors import PathError

PATH_COLUMNS = ("x_mm", "z_mm", "alpha_deg")
MAX_PATH_BYTES = 4 << 20
"""Largest path file read by default (the standard path is 30 kB; 4 MB is 100 000 points)."""


def read_path(source: str | Path, max_bytes: int = MAX_PATH_BYTES, name: str | None = None) -> np.ndarray:
    """Read a path file into an (M, 3) array [x_mm, z_mm, alpha_deg]; PathError names file and line.

    Only a regular file of at most `max_bytes` is read (a device, FIFO or huge file is refused before
    any of it is read, without blocking); `name` is how errors call the file (default: its path).
    """
    file = Path(source)
    name = name or str(file)
    try:
        fd = os.open(file, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise PathError(f"{name}: cannot read path file: {exc.strerror or exc}") from exc
    with os.fdopen(fd, "rb") as f:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise PathError(f"{name}: not a regular file")
        if info.st_size > max_bytes:
            raise PathError(f"{name}: {info.st_size} bytes, more than the {max_bytes} a path file may have")
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise PathError(f"{name}: more than the {max_bytes} bytes a path file may have")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise PathError(f"{name}:{line}: not UTF-8 text") from exc
    return parse_path(text, name)


def parse_path(text: str, name: str = "<path>") -> np.ndarray:
    """Parse the CSV text of a path (format in the module docstring) into an (M, 3) array."""
    rows = [
        (n, line)
        for n, line in enumerate(text.splitlines(), start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not rows:
        raise PathError(f"{name}: empty path file (expected a header {','.join(PATH_COLUMNS)})")
    header_line, header = rows[0]
    names = [c.strip() for c in next(csv.reader(io.StringIO(header)))]
    unknown = [k for k, c in enumerate(names, start=1) if c not in PATH_COLUMNS]
    missing = [c for c in PATH_COLUMNS if c not in names]
    if unknown or missing or len(set(names)) != len(names):
        what = (
            f"column {unknown[0]} of {len(names)} is not a known column"
            if unknown
            else (f"missing column {missing[0]!r}" if missing else "repeated column")
        )
        raise PathError(f"{name}:{header_line}: {what}; the header must name {','.join(PATH_COLUMNS)}")
    order = [names.index(c) for c in PATH_COLUMNS]
    values = np.empty((len(rows) - 1, 3))
    for k, (n, line) in enumerate(rows[1:]):
        cells = next(csv.reader(io.StringIO(line)))
        if len(cells) != len(names):
            raise PathError(f"{name}:{n}: expected {len(names)} values, got {len(cells)}")
        for j, col in enumerate(order):
            try:
                values[k, j] = float(cells[col])
            except ValueError as exc:
                raise PathError(f"{name}:{n}: {PATH_COLUMNS[j]} is not a number") from exc
    lines = [n for n, _ in rows[1:]]
    return check_path(values, name, lines)


def check_path(path_B, name: str = "<path>", lines: list[int] | None = None) -> np.ndarray:
    """Validate an (M, 3) path array [x_mm, z_mm, alpha_deg]: finite, >= 2 points, x increasing."""
    arr = np.asarray(path_B, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise PathError(f"{name}: a path is an (M, 3) array [x_mm, z_mm, alpha_deg], got shape {arr.shape}")
    where = (lambda i: f"{name}:{lines[i]}") if lines else (lambda i: f"{name}: point {i}")
    bad = ~np.isfinite(arr)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise PathError(f"{where(int(i))}: {PATH_COLUMNS[j]} is not finite")
    if len(arr) < 2:
        raise PathError(f"{name}: a path needs at least 2 points, got {len(arr)}")
    back = np.flatnonzero(np.diff(arr[:, 0]) <= 0.0)
    if back.size:
        i = int(back[0]) + 1
        raise PathError(
            f"{where(i)}: x_mm is not greater than the previous point's; the path must advance along X_B"
        )
    return arr


def load_path(cfg: CellConfig, path_B=None) -> np.ndarray:
    """The path in frame B: `path_B` (array or file) if given, else the config's trajectory.path."""
    if path_B is None:
        return read_path(cfg.resolve(cfg.trajectory.path))
    if isinstance(path_B, str | Path):
        return read_path(path_B)
    return check_path(path_B)


# -- homogeneous transforms -------------------------------------------------------------------------
def homogeneous(rotation: Rotation, translation) -> np.ndarray:
    """4x4 transform(s) [R, p; 0, 1] from a scipy Rotation (one or N) and translation(s) (..., 3)."""
    p = np.asarray(translation, dtype=float)
    m = rotation.as_matrix()
    out = np.zeros((*np.broadcast_shapes(m.shape[:-2], p.shape[:-1]), 4, 4))
    out[..., :3, :3] = m
    out[..., :3, 3] = p
    out[..., 3, 3] = 1.0
    return out


def nacelle_transform(cfg: CellConfig) -> np.ndarray:
    """A_T_B = [R_Z(beta), (x, y, z)] (eq. 8): the nacelle frame B in the platform frame A."""
    n = cfg.trajectory.nacelle
    return homogeneous(Rotation.from_euler("z", n.beta_deg, degrees=True), n.position_mm)


def path_transforms(path_B: np.ndarray) -> np.ndarray:
    """B_i = [R_Y(alpha_i), (x_i, 0, z_i)] (eq. 7) as (M, 4, 4)."""
    p = np.stack([path_B[:, 0], np.zeros(len(path_B)), path_B[:, 1]], axis=-1)
    return homogeneous(Rotation.from_euler("y", path_B[:, 2:3], degrees=True), p)


def pose_transforms(pose: np.ndarray) -> np.ndarray:
    """Platform poses (..., 5) as target transforms (..., 4, 4): [RotY(theta) RotZ(psi), (x, y, z)]."""
    return homogeneous(PosePlatform.rotation(pose), np.asarray(pose)[..., :3])


def transforms_to_poses(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Target transforms (N, 4, 4) to platform poses (N, 5) and the leftover roll (N,) in degrees.

    Position is kept exactly; the orientation is met by its engine axis only (the platform has no roll).
    """
    T = np.asarray(T, dtype=float).reshape(-1, 4, 4)
    pitch, yaw, roll = PosePlatform.pitch_yaw_from_rotation(Rotation.from_matrix(T[:, :3, :3]))
    return np.column_stack([T[:, :3, 3], pitch, yaw]), np.atleast_1d(roll)


def path_in_A(path_B: np.ndarray, A_T_B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The path in frame A (eq. 9) as platform poses (M, 5), with the leftover roll (M,) in degrees."""
    return transforms_to_poses(A_T_B @ path_transforms(path_B))


def apply_transform(T: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N, 5) moved by a rigid transform T (4x4 in A, on the left as in eq. 13), and the roll (N,).

    Closed form of transforms_to_poses(T @ pose_transforms(pose)) (no per-pose Rotation objects, so a
    whole remaining path takes a millisecond): the target's engine axis d = RotY(theta) RotZ(psi) e_x
    and its y axis e move with R; pitch and yaw follow from R d, the roll is the angle from the
    platform's y axis at the new pitch and yaw to R e, about R d.
    """
    T = np.asarray(T, dtype=float)
    cols = np.ascontiguousarray(np.asarray(pose, dtype=float).T)  # (5, N): contiguous components
    R = T[:3, :3]
    th, ps = np.radians(cols[3]), np.radians(cols[4])
    ct, st, cp, sp = np.cos(th), np.sin(th), np.cos(ps), np.sin(ps)
    d = _rotate(R, ct * cp, sp, -st * cp)
    e = _rotate(R, -ct * sp, cp, st * sp)
    yaw = np.arcsin(np.clip(d[1], -1.0, 1.0))
    pitch = np.arctan2(-d[2], d[0])
    ct, st, cp, sp = np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    y = (-ct * sp, cp, st * sp)  # the platform's y axis at the new pitch and yaw
    cross_dot_d = (y[1] * e[2] - y[2] * e[1]) * d[0] + (y[2] * e[0] - y[0] * e[2]) * d[1]
    cross_dot_d += (y[0] * e[1] - y[1] * e[0]) * d[2]
    roll = np.arctan2(cross_dot_d, y[0] * e[0] + y[1] * e[1] + y[2] * e[2])
    moved = np.empty_like(cols)
    moved[:3] = _rotate(R, cols[0], cols[1], cols[2])
    moved[:3] += T[:3, 3:]
    moved[3] = np.degrees(pitch)
    moved[4] = np.degrees(yaw)
    return moved.T, np.degrees(roll)  # (N, 5) in column-major memory (fast column access for IK)


def _rotate(R: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, ...]:
    """Components of R @ (x, y, z) for component arrays."""
    return tuple(R[i, 0] * x + R[i, 1] * y + R[i, 2] * z for i in range(3))
