"""`laser:` section: the four laser displacement sensors, their calibration, normals and alignment.

Every key beyond `sensors` has a default, so a cell.yaml that names only the sensors stays valid.
Units: mm and degrees. Frames: the tool frame (drill along +Z_tool, beams roughly along +Z_tool)
and the platform frame A.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from .base import NonNegativeFloat, PositiveFloat, Section, Vec3

Finite = Annotated[float, Field(allow_inf_nan=False)]


class LaserSensorConfig(Section):
    """Nominal mounting of one sensor in the tool frame (used by the simulator and the pose planner).

    origin_mm: beam origin p_i, mm. direction: beam direction u_i (normalized on use).
    """

    origin_mm: Vec3
    direction: Vec3


class PanelConfig(Section):
    """The panel's curvature from CAD, for the known-radius normal correction (method `radius`).

    shape: plane, sphere (doubly curved) or cylinder (singly curved).
    radius_mm: radius of curvature, mm; positive when the panel bulges toward the tool (outer skin
      seen from outside), negative when it is hollow toward the tool.
    axis: cylinder axis direction in the tool frame (required for a cylinder).
    """

    shape: Literal["plane", "sphere", "cylinder"] = "plane"
    radius_mm: Finite | None = None
    axis: Vec3 | None = None

    @model_validator(mode="after")
    def _complete(self) -> PanelConfig:
        if self.shape != "plane" and (self.radius_mm is None or abs(self.radius_mm) < 1.0):
            raise ValueError(f"a {self.shape} panel needs radius_mm with |radius_mm| >= 1")
        if self.shape == "cylinder" and (self.axis is None or sum(a * a for a in self.axis) < 1e-12):
            raise ValueError("a cylinder panel needs a non-zero axis direction")
        return self


class NormalValidityConfig(Section):
    """When a measured normal is refused.

    max_residual_mm: largest RMS distance of the spots from the fitted model (plane or curved), mm,
      beyond what a panel of `min_radius_mm` explains; above it a beam hit a hole or a fastener head,
      or the panel is more curved than allowed.
    min_radius_mm: smallest radius of curvature of the panels (cylinders, spheres, either sign), mm:
      the plane residual such a panel gives at the measured spot pattern is allowed on top of
      `max_residual_mm` (R2000 is ordinary fuselage skin). Only the plane-residual check uses it;
      method `radius` checks its own model's residual.
    max_tilt_deg: largest tilt between +Z_tool and the normal that is still trusted, degrees.
    """

    max_residual_mm: PositiveFloat = 0.02
    min_radius_mm: PositiveFloat = 2000.0
    max_tilt_deg: PositiveFloat = 15.0


class CalibrationLimitsConfig(Section):
    """When a calibration is refused (least-squares method).

    min_poses: fewest plate poses. min_tilt_deg: smallest spread of plate tilt (largest angle of a
    plate normal from their mean), degrees, in each of two directions. min_standoff_mm: smallest
    spread (max - min) of every sensor's readings, mm. max_condition: largest condition number of the
    column-equilibrated design matrix. max_rms_mm: largest RMS plane residual, mm (above it the data
    are inconsistent). max_direction_sigma_deg / max_spot_sigma_mm: largest predicted standard
    deviation of a beam direction and of a spot at the working stand-off. max_norm_error: largest
    | |u| - 1 | of the linear solution's direction (it ignores the unit constraint, so a large
    departure means data that do not fit together or do not determine the beam).
    """

    min_poses: Annotated[int, Field(ge=6)] = 10
    min_tilt_deg: PositiveFloat = 3.0
    min_standoff_mm: PositiveFloat = 10.0
    max_condition: PositiveFloat = 1000.0
    max_rms_mm: PositiveFloat = 0.02
    max_direction_sigma_deg: PositiveFloat = 0.1
    max_spot_sigma_mm: PositiveFloat = 0.025
    max_norm_error: PositiveFloat = 0.05


class ToolFrameConfig(Section):
    """Pose of the tool frame (drilling tool and lasers, fixed to the cell) in the platform frame A.

    position_mm: tool origin in A, mm. rpy_deg: orientation R = RotZ(yaw) RotY(pitch) RotX(roll),
    degrees (scipy `from_euler('xyz', [roll, pitch, yaw])`). The platform turns the panel only
    about Y_A (pitch) and its own normal (yaw), so alignment needs the tool axis across both, i.e.
    near +-X_A: the default drills along -X_A, 85 mm in front of the target at the home pose.
    """

    position_mm: Vec3 = Field(default_factory=lambda: [1585.0, 0.0, 900.0])
    rpy_deg: Vec3 = Field(default_factory=lambda: [0.0, -90.0, 0.0])


class AlignConfig(Section):
    """Normal alignment loop (gateway.align).

    tolerance_deg: stop when the tilt is within this, degrees (process requirement 0.5 degree).
    max_steps: most measure-and-move iterations. max_step_deg: largest rotation of one step, degrees.
    timeout_s: time allowed for one measurement and for one move, s.
    """

    tolerance_deg: PositiveFloat = 0.05
    max_steps: Annotated[int, Field(ge=1, le=100)] = 8
    max_step_deg: PositiveFloat = 12.0
    timeout_s: PositiveFloat = 10.0


class LaserSimConfig(Section):
    """Simulated sensors (vision.laser.sensors.SimulatedSensors).

    noise_mm: reading noise (1 sigma), mm. linearity_fso: linearity error as a share of full scale
    (e.g. 0.0002 = +-0.02% FSO). mounting_mm / mounting_deg: random mounting error of each simulated
    sensor against the nominal layout (so calibration has something to find). seed: random seed.
    """

    noise_mm: NonNegativeFloat = 0.0005
    linearity_fso: NonNegativeFloat = 0.0
    mounting_mm: NonNegativeFloat = 0.2
    mounting_deg: NonNegativeFloat = 0.5
    seed: int = 7


class LaserConfig(Section):
    """Laser normal measurement.

    sensors: the four sensors' nominal layout in the tool frame.
    calibration: path of the CAL.json written by `cellgate laser calibrate` (relative to the config file).
    range_mm: [near, far] measuring range of each sensor along its beam, mm.
    standoff_mm: working stand-off: distance from the tool origin along +Z_tool to the panel, mm.
    method: normal estimate used by the service: plane, mls, quadric (fitted curvature) or radius
      (known panel curvature from `panel`).
    mls_scale_mm: s of the moving-least-squares weight exp(-d^2/s^2), mm.
    """

    sensors: Annotated[list[LaserSensorConfig], Field(min_length=4, max_length=4)]
    calibration: str | None = None
    range_mm: Annotated[list[PositiveFloat], Field(min_length=2, max_length=2)] = Field(
        default_factory=lambda: [80.0, 160.0]
    )
    standoff_mm: PositiveFloat = 85.0
    method: Literal["plane", "mls", "quadric", "radius"] = "plane"
    mls_scale_mm: PositiveFloat = 10.0
    panel: PanelConfig = Field(default_factory=PanelConfig)
    validity: NormalValidityConfig = Field(default_factory=NormalValidityConfig)
    calibration_limits: CalibrationLimitsConfig = Field(default_factory=CalibrationLimitsConfig)
    tool_in_A: ToolFrameConfig = Field(default_factory=ToolFrameConfig)
    align: AlignConfig = Field(default_factory=AlignConfig)
    sim: LaserSimConfig = Field(default_factory=LaserSimConfig)

    @model_validator(mode="after")
    def _consistent(self) -> LaserConfig:
        if self.range_mm[0] >= self.range_mm[1]:
            raise ValueError(f"range_mm must be [near, far] with near < far, got {self.range_mm}")
        if self.method == "radius" and self.panel.shape == "plane":
            raise ValueError("method 'radius' needs panel.shape sphere or cylinder with radius_mm")
        return self
