"""`camera:` and `target:` sections: pinhole intrinsics and the concentric-ring target."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator

from .base import PositiveFloat, Section

Finite = Annotated[float, Field(allow_inf_nan=False)]


class CameraConfig(Section):
    """Pinhole camera on the nacelle axis (docs/vision.md)."""

    fx: PositiveFloat = Field(description="Focal length along x, px.")
    fy: PositiveFloat = Field(description="Focal length along y, px.")
    cx: Finite = Field(description="Principal point x, px.")
    cy: Finite = Field(description="Principal point y, px.")
    width: Annotated[int, Field(ge=16, le=20000)] = Field(description="Image width, px.")
    height: Annotated[int, Field(ge=16, le=20000)] = Field(description="Image height, px.")
    distance_mm: PositiveFloat = Field(
        description="Camera position on the nacelle axis, x in frame B, mm (it looks along -X_B)."
    )
    distortion: Annotated[list[Finite], Field(min_length=4, max_length=8)] | None = Field(
        None, description="Optional OpenCV distortion coefficients [k1, k2, p1, p2, k3]."
    )
    rate_hz: Annotated[float, Field(gt=0, le=1000, allow_inf_nan=False)] = Field(
        10.0, description="Frame rate of the (simulated) camera, frames/s; the service must keep up with it."
    )
    encoding: Literal["mono8", "png"] = Field(
        "mono8", description='How the simulator sends frames on camera/image: "mono8" (raw bytes) or "png".'
    )
    full_solve_every: Annotated[int, Field(ge=1, le=100000)] = Field(
        50,
        description="The service re-runs the full solve (detection, ellipses, low-rank) every this many "
        "frames "
        "and whenever tracking is lost; in between it tracks from the previous frame.",
    )
    noise_grey: Annotated[float, Field(ge=0, le=100, allow_inf_nan=False)] = Field(
        2.0,
        description="Expected sensor noise (1 sigma, grey levels): the simulator's default and the bench's "
        "Cramer-Rao bound (the pose fit measures the noise on every frame).",
    )
    blur_px: Annotated[float, Field(ge=0, le=20, allow_inf_nan=False)] = Field(
        1.0,
        description="Expected optical blur (Gaussian sigma, px): the simulator's default and the pose fit's "
        "starting value.",
    )


class TargetConfig(Section):
    """Concentric-ring target on the engine's front face."""

    ring_edges_mm: Annotated[list[PositiveFloat], Field(min_length=1)] = Field(
        description="Increasing radii (mm), an odd number, where the rings change colour: the band "
        "r(k-1)..r(k) "
        "(r0 = 0) is black for odd k, white for even k; the plate is white to 1.2 * r_last. At near "
        "range an inner odd count of edges (at least 3) whose white band reaches 1.2 times its last "
        "edge is measured when the outer rings leave the image."
    )

    @field_validator("ring_edges_mm")
    @classmethod
    def _odd_increasing(cls, radii: list[float]) -> list[float]:
        if len(radii) % 2 != 1:
            raise ValueError(f"must hold an odd number of radii, got {len(radii)}")
        for k in range(1, len(radii)):
            if not radii[k] > radii[k - 1]:
                raise ValueError(f"must be increasing: r[{k}] = {radii[k]} <= r[{k - 1}] = {radii[k - 1]}")
        return radii
