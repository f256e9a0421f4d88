"""The whole cell configuration: one YAML file, one validated, immutable object."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import Field, PrivateAttr, model_validator

from .axes import AxesConfig
from .base import Section
from .bus import CanConfig
from .camera import CameraConfig, TargetConfig
from .correction import CorrectionConfig
from .kinematics import KinematicsConfig
from .laser import LaserConfig
from .simulation import DrivesConfig
from .supervision import GatewayConfig
from .trajectory import TrajectoryConfig
from .zenoh import ZenohConfig


class CellConfig(Section):
    """Root of the config file: one section per component; docs/config.md lists every key."""

    cell_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]+$")] = Field(
        description="Cell identifier, the <id> of the Zenoh key space cell/<id>/..."
    )
    cycle_ms: Annotated[float, Field(ge=0.5, le=100.0)] = Field(
        2.0, description="Real-time cycle (the SYNC period), ms."
    )
    kinematics: KinematicsConfig = Field(description="Geometry of the pose platform.")
    axes: AxesConfig = Field(description="The five axes X, Y, B1, B2, C: node ids, scaling, limits.")
    camera: CameraConfig = Field(description="The camera on the nacelle axis.")
    target: TargetConfig = Field(description="The concentric-ring target on the engine's front face.")
    laser: LaserConfig = Field(description="The laser displacement sensors, their calibration and alignment.")
    can: CanConfig = Field(default_factory=CanConfig, description="The CAN adapter.")
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig, description="How every process joins Zenoh.")
    trajectory: TrajectoryConfig = Field(description="The standard path, the nacelle calibration, job files.")
    correction: CorrectionConfig = Field(
        default_factory=CorrectionConfig, description="Online correction of the running job from vision."
    )
    gateway: GatewayConfig = Field(
        default_factory=GatewayConfig, description="The daemon: boot, bus budget, loop, supervision, record."
    )
    drives: DrivesConfig = Field(default_factory=DrivesConfig, description="The simulated drives.")

    _base_dir: Path = PrivateAttr(default_factory=Path.cwd)

    @model_validator(mode="after")
    def _read_inside_the_cycle(self) -> CellConfig:
        g, cycle_us = self.gateway, self.cycle_ms * 1000.0
        if not g.spin_us < self.read_us < cycle_us:
            auto = "" if g.read_us else " (half the cycle)"
            raise ValueError(
                f"gateway.read_us = {self.read_us:g}{auto} must lie between gateway.spin_us ({g.spin_us:g}) "
                f"and the cycle ({cycle_us:g} us): the loop reads the bus, then spins to the SYNC"
            )
        return self

    @property
    def read_us(self) -> float:
        """When the loop reads the bus, us before each SYNC (gateway.read_us, 0 = half the cycle)."""
        return self.gateway.read_us or self.cycle_ms * 500.0

    @property
    def base_dir(self) -> Path:
        """Directory of the config file; relative paths in the config are taken from here."""
        return self._base_dir

    def resolve(self, path: str | Path) -> Path:
        """A path from the config, made absolute relative to the config file's directory."""
        p = Path(path).expanduser()
        return p if p.is_absolute() else (self._base_dir / p).resolve()

    @property
    def cycle_s(self) -> float:
        return self.cycle_ms / 1000.0

    @property
    def extrapolation_cycles(self) -> int:
        """SYNCs a drive bridges on its last set-point velocity (gateway.setpoint_extrapolation_ms)."""
        return min(255, int(self.gateway.setpoint_extrapolation_ms / self.cycle_ms + 1e-9))
