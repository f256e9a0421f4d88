"""The camera simulator: renders the target at the current true pose and publishes the frames.

Frames go to `cell/<id>/camera/image` (payload: the image, attachment: CameraFrame JSON metadata;
see gateway.messaging.vision). The cell plant (or the demo) calls `publish(pose_B)` with the true
target pose in frame B each time a frame is due; `run()` does it at camera.rate_hz from a callback.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from gateway.config import CellConfig
from gateway.messaging import KeySpace, open_session
from gateway.messaging.vision import encode_frame

from .render import Effects, render_frame

__all__ = ["CameraSimulator", "render_frame"]


class CameraSimulator:
    """Publishes rendered frames; owns its Zenoh session unless one is given."""

    def __init__(self, cfg: CellConfig, effects: Effects | None = None, session=None, seed: int = 0):
        self.cfg = cfg
        self.effects = effects or Effects()
        self.rng = np.random.default_rng(seed)
        self._own = session is None
        self.session = session if session is not None else open_session(cfg)
        self.publisher = self.session.declare_publisher(KeySpace(cfg.cell_id).camera_image)
        self.seq = 0

    def publish(self, pose_B: Sequence[float], stamp: float | None = None) -> int:
        """Render the target at pose [x, y, z, roll, pitch, yaw] (frame B) and publish it; its seq."""
        stamp = time.time() if stamp is None else stamp
        return self.publish_image(render_frame(self.cfg, pose_B, self.rng, self.effects), stamp)

    def publish_image(self, img: np.ndarray, stamp: float | None = None) -> int:
        """Publish an already rendered (or recorded) 8-bit frame; its seq."""
        stamp = time.time() if stamp is None else stamp
        payload, meta = encode_frame(img, stamp, self.seq, self.cfg.camera.encoding)
        self.publisher.put(payload, attachment=meta)
        self.seq += 1
        return self.seq - 1

    def run(self, pose_of_time: Callable[[float], Sequence[float]], stop: threading.Event) -> None:
        """Publish frames at camera.rate_hz of the pose `pose_of_time(t)` until `stop` is set."""
        period = 1.0 / self.cfg.camera.rate_hz
        nxt = time.monotonic()
        while not stop.is_set():
            t = time.time()
            self.publish(pose_of_time(t), stamp=t)
            nxt += period
            stop.wait(max(0.0, nxt - time.monotonic()))

    def close(self) -> None:
        self.publisher.undeclare()
        if self._own:
            self.session.close()
