"""A stand-in vision service: the true target pose plus noise, published as vision poses.

    python -m cellgate.demo.pose_feed --config CFG [--hz H] [--sigma-mm S] [--sigma-deg D] [--seed N]
        [--yaw-error DEG] [--pitch-error DEG] [--offset MM MM MM]

From each new status (StatusFollower: the axes' actual positions and when the drives sampled them)
it publishes on cell/<id>/vision/pose, at `hz`, the pose the vision service would measure: the
true target pose in the real nacelle frame (cellgate.demo.plant.CellPlant, off by the calibration
error), plus Gaussian noise of the stated sigma, stamped with the status's actual_stamp, carrying
that sigma. No image is rendered: the soak and the fault tests exercise the gateway's side of the
vision link at a camera's real rate, which rendering on this machine cannot reach.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

import numpy as np

from gateway.config import load_config
from gateway.messaging import KeySpace, encode, open_session
from gateway.messaging.vision import PoseSigma, VisionPose

from . import error_args, error_of
from .follow import StatusFollower
from .plant import CellPlant


class PoseFeed:
    """Publishes from a thread of its own until close()."""

    def __init__(self, session, plant: CellPlant, hz: float, sigma_mm: float, sigma_deg: float, seed):
        self.plant, self.period = plant, 1.0 / hz
        self.noise = np.array([sigma_mm] * 3 + [sigma_deg] * 2)
        self.sigma = PoseSigma(position_mm=[sigma_mm] * 3, rpy_deg=[None, sigma_deg, sigma_deg])
        self.rng = np.random.default_rng(seed)
        self.published = 0
        self._stop = threading.Event()
        self._follower = StatusFollower(session, plant.cfg.cell_id, plant.platform.joints)
        self._pub = session.declare_publisher(KeySpace(plant.cfg.cell_id).vision_pose)
        self._thread = threading.Thread(target=self._run, name="pose-feed", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        stamp = None
        while not self._stop.wait(self.period):
            seen = self._follower.next(0.5)
            if seen is None or seen[1] == stamp:
                continue  # no new feedback: a repeated stamp would be refused as a replay
            q, stamp = seen
            x, y, z, _roll, pitch, yaw = self.plant.target_in_B(q)
            noisy = np.array([x, y, z, pitch, yaw]) + self.rng.normal(0.0, self.noise)
            pose = VisionPose(
                stamp=stamp,
                seq=self.published,
                position_mm=noisy[:3].tolist(),
                rpy_deg=[None, *noisy[3:].tolist()],
                valid=True,
                stage="track",
                latency_ms=1e3 * (time.time() - stamp),
                sigma=self.sigma,
            )
            self._pub.put(encode(pose))
            self.published += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self._pub.undeclare()
        self._follower.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="pose_feed", description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--hz", type=float, default=10.0, help="poses per second (default 10)")
    ap.add_argument("--sigma-mm", type=float, default=0.05, help="position noise, 1 sigma, mm")
    ap.add_argument("--sigma-deg", type=float, default=0.01, help="pitch and yaw noise, 1 sigma, deg")
    ap.add_argument("--seed", type=int, default=1)
    error_args(ap)
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = open_session(cfg)
    feed = PoseFeed(
        session, CellPlant(cfg, error_of(args)), args.hz, args.sigma_mm, args.sigma_deg, args.seed
    )
    try:
        stop.wait()
    finally:
        feed.close()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
