"""The math namespace the kinematics formulas run on: `math` for one pose, numpy for many.

Writing each formula once against `ops` keeps a single source for the model while a single pose
avoids numpy's per-call overhead (a few microseconds per ufunc, which dominates one IK).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

SCALAR = SimpleNamespace(
    sqrt=math.sqrt, sin=math.sin, cos=math.cos, tan=math.tan, atan=math.atan,
    radians=math.radians, degrees=math.degrees,
)  # fmt: skip
VECTOR = SimpleNamespace(
    sqrt=np.sqrt, sin=np.sin, cos=np.cos, tan=np.tan, atan=np.arctan,
    radians=np.radians, degrees=np.degrees,
)  # fmt: skip


def any_true(mask) -> bool:
    """True if a bool or a boolean array holds any True."""
    return bool(mask.any()) if isinstance(mask, np.ndarray) else bool(mask)


def first_true(mask) -> int | None:
    """Index of the first True of a boolean array; None for a plain bool (a single pose)."""
    return int(np.flatnonzero(mask)[0]) if isinstance(mask, np.ndarray) else None


def pick(values, index: int | None) -> float:
    """The value at `index` of an array, or the value itself for a single pose."""
    return float(values if index is None else np.asarray(values)[index])
