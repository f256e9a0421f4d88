"""Offline trajectory (docs/trajectory.md): the standard path to per-cycle axis targets within every limit.

- plan_path(cfg, path_B=None, progress=None) -> Plan: the standard path, time-parameterized.
- replan(plan, index, correction) -> Plan: the rest of a plan with a rigid correction (eq. 13).
- plan_move(cfg_or_platform, q_start, pose_goal) -> Plan: a jerk-limited move from rest to rest;
  plan_joint_move(cfg_or_platform, q_start, q_goal): the same to an axis vector.
"""

from .check import Limits, differences, peak_ratios
from .errors import PathError, TrajectoryError
from .path import parse_path, read_path
from .plan import Plan
from .replan import correction_matrix, plan_joint_move, plan_move, replan
from .timing import duration_lower_bound, plan_path

__all__ = [
    "Limits",
    "PathError",
    "Plan",
    "TrajectoryError",
    "correction_matrix",
    "differences",
    "duration_lower_bound",
    "parse_path",
    "peak_ratios",
    "plan_joint_move",
    "plan_move",
    "plan_path",
    "read_path",
    "replan",
]
