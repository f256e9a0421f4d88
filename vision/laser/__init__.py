"""Laser normal measurement (paper 001): sensor model, simulated sensors on curved panels,
calibration from plate poses, pose planning, normal estimation and the Zenoh service.

Frames: the tool frame (drill along +Z_tool; the beams point roughly that way). Units: mm, degrees.
"""

from .calibration import Calibration, CalibrationRefused, calibrate, load_calibration
from .normal import NormalEstimate, NormalEstimator
from .planes import PlaneData, parse_planes_csv, planes_csv, read_planes_csv
from .sensors import SensorArray, SimulatedSensors
from .surfaces import Feature, Surface, facing_pose

__all__ = [
    "Calibration",
    "CalibrationRefused",
    "Feature",
    "NormalEstimate",
    "NormalEstimator",
    "PlaneData",
    "SensorArray",
    "SimulatedSensors",
    "Surface",
    "calibrate",
    "facing_pose",
    "load_calibration",
    "parse_planes_csv",
    "planes_csv",
    "read_planes_csv",
]
