"""Simulations around the sensors: tracker-measured plate poses for calibration, and a panel riding on
the platform seen by the tool's lasers (the NormalSource of the closed-loop alignment simulation)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from gateway.kinematics import PosePlatform
from gateway.messaging.laser import LaserNormal

from .normal import NormalEstimator
from .planes import PlaneData
from .planner import PlatePose
from .sensors import SimulatedSensors
from .service import normal_message
from .surfaces import Surface


def simulate_planes(
    sim: SimulatedSensors,
    poses: Sequence[PlatePose],
    tracker_mm: float = 0.005,
    tracker_deg: float = 0.005,
    rng: np.random.Generator | None = None,
) -> PlaneData:
    """Readings of `sim` on a plate at each pose, and the plate planes as a laser tracker reports them.

    The tracker's plane has a normal error of tracker_deg (1 sigma, about a random in-plane axis
    through the plate point on the tool axis, where the tracker's points are centred) and a distance
    error of tracker_mm (1 sigma). Poses where a beam reads nothing are skipped.
    """
    rng = rng or np.random.default_rng()
    normals, ds, readings = [], [], []
    for pose in poses:
        plate = pose.surface()
        r = sim.read(plate)
        if not np.isfinite(r).all():
            continue
        n = plate.rotation.apply([0.0, 0.0, 1.0])
        centre = plate.translation
        axis = np.cross(n, rng.normal(size=3))
        axis /= np.linalg.norm(axis)
        n_meas = Rotation.from_rotvec(np.radians(rng.normal(0.0, tracker_deg)) * axis).apply(n)
        normals.append(n_meas)
        ds.append(n_meas @ centre + rng.normal(0.0, tracker_mm))
        readings.append(r)
    return PlaneData(np.array(normals), np.array(ds), np.array(readings))


def surface_in_tool(panel: Surface, pose, tool_rotation: Rotation, tool_position) -> Surface:
    """The panel (its pose given in the platform's target frame) in the tool frame, for a platform pose."""
    r_p = PosePlatform.rotation(pose)
    t_p = np.asarray(pose, float)[:3]
    inv = tool_rotation.inv()
    return panel.placed(
        inv * r_p * panel.rotation,
        inv.apply(r_p.apply(panel.translation) + t_p - np.asarray(tool_position, float)),
    )


class PanelLaser:
    """Simulated laser normal source: the tool's sensors looking at a panel that rides on the platform.

    pose_of: returns the platform pose (5,) now (e.g. the simulated motion's current_pose).
    """

    def __init__(
        self,
        sim: SimulatedSensors,
        estimator: NormalEstimator,
        panel: Surface,
        tool_rotation: Rotation,
        tool_position,
        pose_of: Callable[[], np.ndarray],
    ):
        self.sim = sim
        self.estimator = estimator
        self.panel = panel
        self.tool_rotation = tool_rotation
        self.tool_position = np.asarray(tool_position, float)
        self.pose_of = pose_of
        self.seq = 0

    def surface(self) -> Surface:
        return surface_in_tool(self.panel, self.pose_of(), self.tool_rotation, self.tool_position)

    def readings(self) -> np.ndarray:
        return self.sim.read(self.surface())

    def measure(self, timeout_s: float = 1.0) -> LaserNormal:
        stamp = time.time()
        msg = normal_message(self.estimator.estimate(self.readings()), stamp, self.seq)
        self.seq += 1
        return msg
