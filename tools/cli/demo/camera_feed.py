"""The plant-driven camera: renders what the real camera would see, from the drives' actual positions.

    python -m cellgate.demo.camera_feed --config CFG [--yaw-error DEG] [--pitch-error DEG] [--offset MM MM MM]

It follows the gateway's status (the axes' actual counts), turns them into the true target pose in
the real nacelle frame (cellgate.demo.plant.CellPlant) and publishes a rendered frame on
cell/<id>/camera/image stamped with the time the drives sampled those positions (the status's
actual_stamp, not its publication time: at 60 mm/s the few ms between them are 0.1-0.3 mm), at
camera.rate_hz or as fast as this machine renders them, whichever is slower; each frame shows the
newest status.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

from gateway.config import load_config
from gateway.messaging import open_session
from vision.render import Effects
from vision.sim_camera import CameraSimulator

from . import error_args, error_of
from .follow import StatusFollower
from .plant import CellPlant

CAMERA_EFFECTS = Effects(supersample=4, oversample=1)
"""The demo's camera, real-time and simulated: 4 x 4 rays on edge pixels and the blur on the pixels
(0.1-0.2 s a frame at 1-4 m, 4-8x quicker than the bench's 16 x 16 rays on a grid twice as fine).
What that costs: edges that move with their sub-pixel phase, up to 0.008 deg of tilt at 2 m
(vision.render.Effects), about 0.02 mm at the engine's 165 mm rings: far inside its tolerance."""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="camera_feed", description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--seed", type=int, default=0)
    error_args(ap)
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    plant = CellPlant(cfg, error_of(args))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    session = open_session(cfg)
    follower = StatusFollower(session, cfg.cell_id, plant.platform.joints)
    camera = CameraSimulator(cfg, CAMERA_EFFECTS, session=session, seed=args.seed)
    period = 1.0 / cfg.camera.rate_hz
    due = time.monotonic()
    try:
        while not stop.wait(max(0.0, due - time.monotonic())):
            due = max(due + period, time.monotonic())
            seen = follower.next(0.5)
            if seen is not None:
                q, stamp = seen
                camera.publish(plant.target_in_B(q), stamp=stamp)
    finally:
        camera.close()
        follower.close()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
