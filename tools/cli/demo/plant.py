"""The simulated cell's plant: where the engine really is, seen from the true nacelle.

The gateway plans in the calibrated nacelle frame A_T_B of the config (eq. 8). Calibration is
never exact: the real nacelle sits at A_T_B * E, E being the calibration error. The camera is fixed
to the real nacelle, so it sees the target in the TRUE frame B; that is what the camera simulator
renders and what the final errors of a run are measured against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from gateway.align import ToolFrame
from gateway.config import CellConfig
from gateway.kinematics import PosePlatform
from gateway.trajectory.path import (
    homogeneous,
    load_path,
    nacelle_transform,
    path_transforms,
    pose_transforms,
)
from vision.laser.surfaces import Surface

DRILL_TILT_DEG = (0.8, -0.6)
"""The engine's skin at the drilling point is not square to the tool once the engine is installed:
its normal is turned this much about Y_A and Z_A (deg) from the tool axis. The drilling step
(`cellgate align`) takes it out."""


def drilling_tool(cfg: CellConfig) -> dict:
    """The demo's `laser.tool_in_A`: the drilling tool as the config orients it, placed to face the
    installed engine's target centre (the nominal path end) at laser.standoff_mm. The shipped tool
    faces the home pose; at the path's end it would be 3 m away and every turn of the alignment
    about its drilling point would swing the engine by tens of mm."""
    tool = ToolFrame.from_config(cfg.laser)
    end = (nacelle_transform(cfg) @ path_transforms(np.atleast_2d(load_path(cfg)[-1]))[0])[:3, 3]
    position = end - cfg.laser.standoff_mm * tool.rotation.apply([0.0, 0.0, 1.0])
    return {"position_mm": [float(v) for v in position], "rpy_deg": list(cfg.laser.tool_in_A.rpy_deg)}


@dataclass(frozen=True)
class CalibrationError:
    """E = [RotZ(yaw) RotY(pitch), offset]: the true nacelle frame in the calibrated one.

    The defaults are the closed-loop case of docs/conventions.md: 0.3 deg yaw, 0.2 deg pitch, 3 mm
    offset (the demo's options repeat them in cellgate/demo/__init__.py; a test keeps them equal).
    """

    yaw_deg: float = 0.3
    pitch_deg: float = 0.2
    offset_mm: tuple[float, float, float] = (0.0, 3.0 / math.sqrt(2.0), 3.0 / math.sqrt(2.0))

    def transform(self) -> np.ndarray:
        rot = Rotation.from_euler("ZY", [self.yaw_deg, self.pitch_deg], degrees=True)
        return homogeneous(rot, self.offset_mm)


class CellPlant:
    """Ground truth of the simulated cell for a given calibration error."""

    def __init__(self, cfg: CellConfig, error: CalibrationError | None = None):
        self.cfg = cfg
        self.platform = PosePlatform.from_config(cfg)
        self.error = error or CalibrationError()
        self.A_T_Btrue = nacelle_transform(cfg) @ self.error.transform()
        self._Btrue_T_A = np.linalg.inv(self.A_T_Btrue)

    def target_in_B(self, q) -> np.ndarray:
        """True target pose [x, y, z (mm), roll, pitch, yaw (deg)] in the real nacelle frame for axes q.

        Angles follow the vision contract: R = Rotation.from_euler('xyz', [roll, pitch, yaw]).
        """
        T = self._target_transform(q)
        rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)
        return np.concatenate([T[:3, 3], rpy])

    def error_to(self, q, goal_B) -> tuple[float, float]:
        """(distance mm, engine-axis angle deg) of the real target from a path pose [x, z, alpha] in B."""
        T = self._target_transform(q)
        G = path_transforms(np.atleast_2d(np.asarray(goal_B, dtype=float)))[0]
        distance = float(np.linalg.norm(T[:3, 3] - G[:3, 3]))
        cos = float(np.clip(T[:3, 0] @ G[:3, 0], -1.0, 1.0))
        return distance, float(np.degrees(np.arccos(cos)))

    def drilling_panel(self) -> Surface:
        """The skin at the drilling point, a plate in the target frame (it rides on the platform):
        where the tool axis meets it at laser.standoff_mm once the engine is installed on the true
        nacelle (the path's end), its normal DRILL_TILT_DEG off the tool axis there."""
        tool = ToolFrame.from_config(self.cfg.laser)
        spot = tool.position + tool.rotation.apply([0.0, 0.0, self.cfg.laser.standoff_mm])
        # local +Z of a Surface faces the tool: the tool's -Z, turned by the skin's tilt
        toward_tool = tool.rotation * Rotation.from_euler("x", 180.0, degrees=True)
        in_A = Rotation.from_euler("yz", DRILL_TILT_DEG, degrees=True) * toward_tool
        T = self.A_T_Btrue @ path_transforms(np.atleast_2d(load_path(self.cfg)[-1]))[0]
        r_p = Rotation.from_matrix(T[:3, :3])
        return Surface.plate(rotation=r_p.inv() * in_A, translation=r_p.inv().apply(spot - T[:3, 3]))

    def normal_error(self, panel: Surface, q) -> float:
        """Angle (deg) between the tool axis and the panel's normal for axes q: what drilling would be off."""
        tool = ToolFrame.from_config(self.cfg.laser)
        r_p = Rotation.from_matrix(pose_transforms(self.platform.forward(np.asarray(q, dtype=float)))[:3, :3])
        normal = (r_p * panel.rotation).apply([0.0, 0.0, 1.0])
        axis = tool.rotation.apply([0.0, 0.0, -1.0])
        return float(np.degrees(np.arccos(np.clip(normal @ axis, -1.0, 1.0))))

    def _target_transform(self, q) -> np.ndarray:
        """The real target frame in the real nacelle frame (4x4) for axes q."""
        return self._Btrue_T_A @ pose_transforms(self.platform.forward(np.asarray(q, dtype=float)))
