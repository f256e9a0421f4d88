"""The camera and the vision service of a simulated-time run, in a process of their own.

Rendering a frame and measuring it cost about as much wall time as the loop's simulation of the
frame period: in the loop's thread they halved the run's speed. Here one worker process renders
and measures the frames in the order they were taken, while the loop goes on simulating; the loop
waits for a pose only at the simulated time it is due (SimCamera.on_tick). The worker's frames and
poses depend on nothing but the seed, the frame's seq and its pose, so a run stays deterministic:
the noise of frame `seq` is drawn from `default_rng([seed, seq])`, and the vision service sees the
frames in the same order every time.

The worker is spawned, not forked: the gateway's threads may be running when it starts.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import Future, ProcessPoolExecutor

import numpy as np

from gateway.config import CellConfig

_worker: dict = {}


class VisionWorker:
    """One process that renders and measures frames, in submission order."""

    def __init__(self, cfg: CellConfig, seed: int):
        self.pool = ProcessPoolExecutor(
            max_workers=1,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_start,
            initargs=(cfg, seed),
        )
        self.pool.submit(int)  # start the process now: its imports take a second or two

    def submit(self, seq: int, pose_B: np.ndarray, stamp: float) -> Future:
        """The VisionPose (as a dict) of frame `seq`, the target at `pose_B` (frame B), taken at `stamp`."""
        return self.pool.submit(_measure, seq, [float(v) for v in pose_B], stamp)

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


def _start(cfg: CellConfig, seed: int) -> None:
    from vision.render import Effects
    from vision.service import VisionService

    _worker.update(cfg=cfg, seed=seed, vision=VisionService(cfg), effects=Effects(supersample=4))


def _measure(seq: int, pose_B: list[float], stamp: float) -> dict:
    from gateway.messaging.vision import CameraFrame
    from vision.render import render_frame

    rng = np.random.default_rng([_worker["seed"], seq])
    img = render_frame(_worker["cfg"], pose_B, rng, _worker["effects"])
    h, w = img.shape
    pose = _worker["vision"].handle(CameraFrame(stamp=stamp, seq=seq, width=w, height=h), img)
    return pose.model_dump()
