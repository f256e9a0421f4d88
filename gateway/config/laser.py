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
    """Nominal mounting of one sensor in the tool frame (used by the simulator and the pose planner)."""

    origin_mm: Vec3 = Field(description="Beam origin p_i in the tool frame, mm.")
    direction: Vec3 = Field(description="Beam direction u_i in the tool frame (normalized on use).")


class PanelConfig(Section):
    """The panel's curvature from CAD, for the known-radius normal correction (method `radius`)."""

    shape: Literal["plane", "sphere", "cylinder"] = Field(
        "plane", description="plane, sphere (doubly curved) or cylinder (singly curved)."
    )
    radius_mm: Finite | None = Field(
        None,
        description="Radius of curvature, mm; positive when the panel bulges toward the tool (outer "
        "skin seen "
        "from outside), negative when it is hollow toward the tool.",
    )
    axis: Vec3 | None = Field(
        None, description="Cylinder axis direction in the tool frame (required for a cylinder)."
    )

    @model_validator(mode="after")
    def _complete(self) -> PanelConfig:
        if self.shape != "plane" and (self.radius_mm is None or abs(self.radius_mm) < 1.0):
            raise ValueError(f"a {self.shape} panel needs radius_mm with |radius_mm| >= 1")
        if self.shape == "cylinder" and (self.axis is None or sum(a * a for a in self.axis) < 1e-12):
            raise ValueError("a cylinder panel needs a non-zero axis direction")
        return self


class NormalValidityConfig(Section):
    """When a measured normal is refused."""

    max_residual_mm: PositiveFloat = Field(
        0.02,
        description="Largest RMS distance of the spots from the fitted model (plane or curved), mm, beyond "
        "what a panel of min_radius_mm explains; above it a beam hit a hole or a fastener head, or the "
        "panel is more curved than allowed.",
    )
    min_radius_mm: PositiveFloat = Field(
        2000.0,
        description="Smallest radius of curvature of the panels (cylinders, spheres, either sign), mm: the "
        "plane residual such a panel gives at the measured spots is allowed on top of max_residual_mm "
        "(R2000 is ordinary fuselage skin).",
    )
    max_tilt_deg: PositiveFloat = Field(
        15.0, description="Largest tilt between +Z_tool and the normal that is still trusted, degrees."
    )


class CalibrationLimitsConfig(Section):
    """When a calibration is refused (least-squares method)."""

    min_poses: Annotated[int, Field(ge=6)] = Field(10, description="Fewest plate poses.")
    min_tilt_deg: PositiveFloat = Field(
        3.0,
        description="Smallest spread of plate tilt (largest angle of a plate normal from their mean) in "
        "each of "
        "two directions, degrees.",
    )
    min_standoff_mm: PositiveFloat = Field(
        10.0, description="Smallest spread (max - min) of every sensor's readings, mm."
    )
    max_condition: PositiveFloat = Field(
        1000.0, description="Largest condition number of the column-equilibrated design matrix."
    )
    max_rms_mm: PositiveFloat = Field(
        0.02, description="Largest RMS plane residual, mm (above it the data are inconsistent)."
    )
    max_direction_sigma_deg: PositiveFloat = Field(
        0.1, description="Largest predicted standard deviation of a beam direction, degrees."
    )
    max_spot_sigma_mm: PositiveFloat = Field(
        0.025, description="Largest predicted standard deviation of a spot at the working stand-off, mm."
    )
    max_norm_error: PositiveFloat = Field(
        0.05,
        description="Largest | |u| - 1 | of the linear solution's direction (it ignores the unit "
        "constraint, so a "
        "large departure means data that do not fit together or do not determine the beam).",
    )


class ToolFrameConfig(Section):
    """Pose of the tool frame (drilling tool and lasers, fixed to the cell) in the platform frame A.

    The platform turns the panel only about Y_A (pitch) and its own normal (yaw), so alignment needs
    the tool axis across both, i.e. near +-X_A: the default drills along -X_A, 85 mm in front of the
    target at the home pose.
    """

    position_mm: Vec3 = Field(
        default_factory=lambda: [1585.0, 0.0, 900.0], description="Tool origin in A, mm."
    )
    rpy_deg: Vec3 = Field(
        default_factory=lambda: [0.0, -90.0, 0.0],
        description="Orientation R = RotZ(yaw) RotY(pitch) RotX(roll), degrees (scipy from_euler('xyz', "
        "[roll, pitch, yaw])).",
    )


class AlignConfig(Section):
    """Normal alignment loop (gateway.align)."""

    tolerance_deg: PositiveFloat = Field(
        0.05, description="Stop when the tilt is within this, degrees (process requirement 0.5 degree)."
    )
    max_steps: Annotated[int, Field(ge=1, le=100)] = Field(8, description="Most measure-and-move iterations.")
    max_step_deg: PositiveFloat = Field(12.0, description="Largest rotation of one step, degrees.")
    timeout_s: PositiveFloat = Field(
        10.0, description="Time allowed for one measurement and for one move, s."
    )


class LaserSimConfig(Section):
    """Simulated sensors (vision.laser.sensors.SimulatedSensors)."""

    noise_mm: NonNegativeFloat = Field(0.0005, description="Reading noise (1 sigma), mm.")
    linearity_fso: NonNegativeFloat = Field(
        0.0, description="Linearity error as a share of full scale (e.g. 0.0002 = +-0.02% FSO)."
    )
    mounting_mm: NonNegativeFloat = Field(
        0.2,
        description="Random mounting position error of each simulated sensor against the nominal layout "
        "(so calibration has something to find), mm.",
    )
    mounting_deg: NonNegativeFloat = Field(
        0.5, description="Random mounting direction error of each simulated sensor, deg."
    )
    seed: int = Field(7, description="Random seed of the simulated sensors.")


class LaserConfig(Section):
    """Laser normal measurement."""

    sensors: Annotated[list[LaserSensorConfig], Field(min_length=4, max_length=4)] = Field(
        description="The four sensors' nominal layout in the tool frame."
    )
    calibration: str | None = Field(
        None,
        description="Path of the CAL.json written by `cellgate laser calibrate` (relative to the config "
        "file).",
    )
    range_mm: Annotated[list[PositiveFloat], Field(min_length=2, max_length=2)] = Field(
        default_factory=lambda: [80.0, 160.0],
        description="[near, far] measuring range of each sensor along its beam, mm.",
    )
    standoff_mm: PositiveFloat = Field(
        85.0, description="Working stand-off: distance from the tool origin along +Z_tool to the panel, mm."
    )
    method: Literal["plane", "mls", "quadric", "radius"] = Field(
        "plane",
        description="Normal estimate used by the service: plane, mls, quadric (fitted curvature) or radius "
        "(known panel curvature from `panel`).",
    )
    mls_scale_mm: PositiveFloat = Field(
        10.0, description="s of the moving-least-squares weight exp(-d^2/s^2), mm."
    )
    panel: PanelConfig = Field(default_factory=PanelConfig, description="The panel's curvature from CAD.")
    validity: NormalValidityConfig = Field(
        default_factory=NormalValidityConfig, description="When a measured normal is refused."
    )
    calibration_limits: CalibrationLimitsConfig = Field(
        default_factory=CalibrationLimitsConfig, description="When a calibration is refused."
    )
    tool_in_A: ToolFrameConfig = Field(
        default_factory=ToolFrameConfig, description="Pose of the tool frame in the platform frame A."
    )
    align: AlignConfig = Field(default_factory=AlignConfig, description="The normal alignment loop.")
    sim: LaserSimConfig = Field(default_factory=LaserSimConfig, description="The simulated sensors.")

    @model_validator(mode="after")
    def _consistent(self) -> LaserConfig:
        if self.range_mm[0] >= self.range_mm[1]:
            raise ValueError(f"range_mm must be [near, far] with near < far, got {self.range_mm}")
        if self.method == "radius" and self.panel.shape == "plane":
            raise ValueError("method 'radius' needs panel.shape sphere or cylinder with radius_mm")
        return self
