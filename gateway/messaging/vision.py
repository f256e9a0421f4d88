"""Camera service messages: frames in (`cell/<id>/camera/image`), poses out (`cell/<id>/vision/pose`).

CameraFrame (from the camera simulator or a camera driver): the Zenoh payload is the image, the
Zenoh attachment is this JSON metadata object:
  stamp: capture time (s), seq: frame number; width, height (px); encoding: "mono8" (payload is
  height*width raw uint8 bytes, row-major) or "png" (payload is a PNG file, 8-bit grayscale).
VisionPose (from the camera service), stamped with the frame's capture stamp and seq:
  position_mm: [x, y, z] target centre in frame B (null if not valid);
  rpy_deg: [roll, pitch, yaw] deg, R = RotZ(yaw) RotY(pitch) RotX(roll); roll is always null
    (a rotationally symmetric target cannot show it); null as a whole if not valid;
  valid; stage: "ellipse" | "lowrank" | "track" | "none"; reason ("" or why not / what was rejected);
  residual: stage 1 edge RMS (px) or the relative rank residual of the unfolded target;
  latency_ms: capture stamp to publication; behind: the service skipped frames to keep up;
  dropped: frames skipped so far;
  sigma (optional, null when not valid or not known): the pose's 1-sigma uncertainty, same frame
    and units as the pose: {"position_mm": [sx, sy, sz], "rpy_deg": [null, s_pitch, s_yaw]},
    positive finite numbers (roll null as in rpy_deg). A pose without it is still valid, so older
    publishers keep working.
"""

from __future__ import annotations

import json
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .schema import Message, MessageError, decode

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
PositiveFinite = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class PoseSigma(BaseModel):
    """1-sigma uncertainty of a VisionPose: position (mm) and [null, pitch, yaw] (deg), frame B."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    position_mm: Annotated[list[PositiveFinite], Field(min_length=3, max_length=3)]
    rpy_deg: Annotated[list[PositiveFinite | None], Field(min_length=3, max_length=3)]

    @model_validator(mode="after")
    def _roll_unmeasured(self) -> PoseSigma:
        if self.rpy_deg[0] is not None:
            raise ValueError("sigma.rpy_deg[0] (roll) must be null: it is not measured")
        if self.rpy_deg[1] is None or self.rpy_deg[2] is None:
            raise ValueError("sigma.rpy_deg: pitch and yaw sigma must be numbers")
        return self


class CameraFrame(Message):
    """Metadata of one camera frame (the Zenoh attachment of a `camera/image` sample)."""

    width: Annotated[int, Field(ge=1, le=20000)]
    height: Annotated[int, Field(ge=1, le=20000)]
    encoding: Literal["mono8", "png"] = "mono8"


class VisionPose(Message):
    """A measured target pose in frame B; see the module docstring for the fields."""

    position_mm: Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)] | None
    rpy_deg: Annotated[list[FiniteFloat | None], Field(min_length=3, max_length=3)] | None
    valid: bool
    stage: Literal["ellipse", "lowrank", "track", "none"]
    reason: str = ""
    residual: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = None
    latency_ms: Annotated[float, Field(allow_inf_nan=False)] | None = None
    behind: bool = False
    dropped: Annotated[int, Field(ge=0)] = 0
    sigma: PoseSigma | None = None

    @model_validator(mode="after")
    def _consistent(self) -> VisionPose:
        if self.rpy_deg is not None and self.rpy_deg[0] is not None:
            raise ValueError("rpy_deg[0] (roll) must be null: it is not measured")
        if self.rpy_deg is not None and (self.rpy_deg[1] is None or self.rpy_deg[2] is None):
            raise ValueError("rpy_deg: pitch and yaw must be numbers")
        if self.valid and (self.position_mm is None or self.rpy_deg is None):
            raise ValueError("a valid pose needs position_mm and rpy_deg")
        if self.sigma is not None and self.position_mm is None:
            raise ValueError("sigma without a pose")
        return self


def encode_frame(img: np.ndarray, stamp: float, seq: int, encoding: str = "mono8") -> tuple[bytes, bytes]:
    """(payload, attachment) of a camera frame: raw uint8 or PNG bytes, and the JSON metadata."""
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ValueError(f"camera frames are 2-D uint8 images, got {img.dtype} {img.shape}")
    meta = CameraFrame(stamp=stamp, seq=seq, width=img.shape[1], height=img.shape[0], encoding=encoding)
    if encoding == "png":
        import cv2

        ok, buf = cv2.imencode(".png", img)
        if not ok:
            raise ValueError("PNG encoding failed")
        payload = buf.tobytes()
    else:
        payload = np.ascontiguousarray(img).tobytes()
    return payload, json.dumps(meta.model_dump(mode="json")).encode()


def decode_frame(payload: bytes, attachment: bytes | None) -> tuple[CameraFrame, np.ndarray]:
    """Metadata and image of a camera sample; MessageError (one line) on anything inconsistent."""
    if attachment is None:
        raise MessageError("CameraFrame: the sample has no metadata attachment")
    meta = decode(CameraFrame, attachment)
    if meta.encoding == "png":
        import cv2

        img = cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim != 2 or img.dtype != np.uint8:
            raise MessageError("CameraFrame: payload is not an 8-bit grayscale PNG")
        if img.shape != (meta.height, meta.width):
            raise MessageError(
                f"CameraFrame: PNG is {img.shape[1]}x{img.shape[0]}, metadata says {meta.width}x{meta.height}"
            )
        return meta, img
    if len(payload) != meta.width * meta.height:
        raise MessageError(
            f"CameraFrame: payload has {len(payload)} bytes, {meta.width}x{meta.height} mono8 needs "
            f"{meta.width * meta.height}"
        )
    return meta, np.frombuffer(payload, np.uint8).reshape(meta.height, meta.width)
