"""Calibration data: plate planes from the laser tracker and the four readings, as the CSV contract.

CSV columns `a,b,c,d,l1,l2,l3,l4`: the plate plane a x + b y + c z = d in the tool frame (mm) and
the four readings (mm), one plate pose per row. (a, b, c) need not be unit: each row is scaled so
that it is, which leaves the plane unchanged.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

COLUMNS = ("a", "b", "c", "d", "l1", "l2", "l3", "l4")


@dataclass(frozen=True)
class PlaneData:
    """K plate poses: unit normals (K, 3), distances d (K,) with n . x = d, readings (K, 4) mm."""

    normals: np.ndarray
    d: np.ndarray
    readings: np.ndarray

    def __post_init__(self) -> None:
        if not (np.isfinite(self.normals).all() and np.isfinite(self.d).all()):
            raise ValueError("plate planes contain NaN or infinity")
        if not np.isfinite(self.readings).all():
            k, i = np.argwhere(~np.isfinite(self.readings))[0]
            raise ValueError(f"pose {k + 1}: reading l{i + 1} is missing (out of range or no return)")

    @property
    def poses(self) -> int:
        return len(self.d)

    def subset(self, index) -> PlaneData:
        return PlaneData(self.normals[index], self.d[index], self.readings[index])

    def check_range(self, range_mm) -> None:
        """ValueError naming the first reading outside the sensors' measuring range."""
        near, far = range_mm
        bad = (self.readings < near) | (self.readings > far)
        if bad.any():
            k, i = np.argwhere(bad)[0]
            raise ValueError(
                f"pose {k + 1}: reading l{i + 1} = {self.readings[k, i]:g} mm is outside the "
                f"measuring range {near:g}-{far:g} mm"
            )


def unit_planes(abc, d) -> tuple[np.ndarray, np.ndarray]:
    """Scale plane rows so that (a, b, c) is unit; ValueError for a zero normal."""
    abc = np.asarray(abc, dtype=float)
    d = np.asarray(d, dtype=float)
    norm = np.linalg.norm(abc, axis=-1)
    if (norm < 1e-9).any() or not np.isfinite(norm).all():
        k = int(np.flatnonzero((norm < 1e-9) | ~np.isfinite(norm))[0])
        raise ValueError(f"pose {k + 1}: plane normal (a, b, c) is zero or not finite")
    return abc / norm[:, None], d / norm


def parse_planes_csv(text: str, source: str = "planes CSV") -> PlaneData:
    """Parse the CSV contract; every problem is a one-line ValueError naming the row and column."""
    reader = csv.reader(io.StringIO(text))
    rows = [r for r in reader if any(c.strip() for c in r)]
    if not rows:
        raise ValueError(f"{source}: empty, expected a header {','.join(COLUMNS)} and one row per pose")
    header = [h.strip().lower() for h in rows[0]]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise ValueError(f"{source}: header lacks column(s) {', '.join(missing)} (need {','.join(COLUMNS)})")
    index = [header.index(c) for c in COLUMNS]
    values = np.empty((len(rows) - 1, len(COLUMNS)))
    for k, row in enumerate(rows[1:]):
        if len(row) != len(header):
            raise ValueError(f"{source}: row {k + 2} has {len(row)} fields, the header has {len(header)}")
        for j, col in zip(index, COLUMNS):
            try:
                v = float(row[j])
            except ValueError as exc:
                raise ValueError(f"{source}: row {k + 2}, column {col}: not a number: {row[j]!r}") from exc
            if not math.isfinite(v):
                raise ValueError(f"{source}: row {k + 2}, column {col}: must be finite, got {row[j]!r}")
            values[k, COLUMNS.index(col)] = v
    if len(values) == 0:
        raise ValueError(f"{source}: no data rows")
    try:
        normals, d = unit_planes(values[:, :3], values[:, 3])
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from exc
    return PlaneData(normals, d, values[:, 4:])


def read_planes_csv(path: str | Path) -> PlaneData:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read: {getattr(exc, 'strerror', None) or exc}") from exc
    return parse_planes_csv(text, source=str(path))


def planes_csv(data: PlaneData) -> str:
    """The CSV text of `data` (full float precision, so that parse(write(x)) == x)."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(COLUMNS)
    for n, d, r in zip(data.normals, data.d, data.readings):
        w.writerow([repr(float(v)) for v in (*n, d, *r)])
    return out.getvalue()
