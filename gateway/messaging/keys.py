"""The cell's Zenoh key space (docs/zenoh.md): `cell/<id>/...`."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class KeySpace:
    """Key expressions of one cell."""

    cell_id: str

    @property
    def root(self) -> str:
        return f"cell/{self.cell_id}"

    @property
    def vision_pose(self) -> str:
        """Measured target pose in frame B (vision service)."""
        return f"{self.root}/vision/pose"

    @property
    def laser_normal(self) -> str:
        """Measured surface normal in the tool frame (laser service)."""
        return f"{self.root}/laser/normal"

    @property
    def gateway_status(self) -> str:
        """Gateway state, axes, job progress, corrections (published by the daemon)."""
        return f"{self.root}/gateway/status"

    def gateway_cmd(self, verb: str) -> str:
        """Queryable command of the daemon, e.g. start, pause, resume, abort, align."""
        return f"{self.root}/gateway/cmd/{verb}"

    @property
    def camera_image(self) -> str:
        """Raw frames from the camera simulator or driver."""
        return f"{self.root}/camera/image"

    @property
    def laser_raw(self) -> str:
        """Raw readings from the laser simulator or driver."""
        return f"{self.root}/laser/raw"
