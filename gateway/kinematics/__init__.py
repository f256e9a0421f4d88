"""Kinematics of the 5-axis pose platform: the lift-and-tilt mechanism, the full chain, joint space."""

from .errors import AxisLimitError, KinematicsError, WorkspaceError
from .lift import ScissorLift
from .limits import JointSpace
from .platform import POSE_FIELDS, PosePlatform

__all__ = [
    "POSE_FIELDS",
    "AxisLimitError",
    "JointSpace",
    "KinematicsError",
    "PosePlatform",
    "ScissorLift",
    "WorkspaceError",
]
