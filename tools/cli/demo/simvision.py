"""The camera and the vision service of a simulated-time run, in a process of their own.

Rendering a frame and measuring it cost about as much wall time as the loop's simulation of the
frame period: in the loop's thread they halved the run's speed. Here one worker process renders
and measures the frames in the order they were taken, while the loop goes on simulating; the loop
waits for a pose only at the simulated time it may be due (SimCamera.on_tick). The worker's frames
and poses depend on nothing but the seed, the frame's seq and its pose, so a run stays
deterministic: the noise of frame `seq` is drawn from `default_rng([seed, seq])`, and the vision
service sees the frames in the same order every time.

The worker is `python -m cellgate.demo.simvision`, talking pickles over its stdin and stdout, not
a multiprocessing child: a fork would copy the gateway's threads' locks, and a spawn re-imports the
caller's main script (which breaks a script without a `__main__` guard).
"""

from __future__ import annotations

import pickle
import subprocess
import sys

import numpy as np

from gateway.config import CellConfig
from gateway.errors import CellgateError


class VisionWorkerError(CellgateError, RuntimeError):
    """The worker process failed or died; the message says how."""


class VisionWorker:
    """One process that renders and measures frames; poses come back in the order frames went in."""

    def __init__(self, cfg: CellConfig, seed: int):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "cellgate.demo.simvision"], stdin=subprocess.PIPE, stdout=subprocess.PIPE
        )
        self._send((cfg, seed))  # it imports and builds the service while the gateway starts

    def submit(self, seq: int, pose_B: np.ndarray, stamp: float) -> None:
        """Frame `seq`: the target at `pose_B` (frame B), taken at `stamp`."""
        self._send((seq, [float(v) for v in pose_B], stamp))

    def next_pose(self) -> dict:
        """The VisionPose (as a dict) of the oldest frame submitted and not yet returned (waits)."""
        try:
            reply = pickle.load(self.proc.stdout)
        except (EOFError, pickle.UnpicklingError) as exc:
            raise VisionWorkerError(f"the vision worker died (exit code {self.proc.poll()})") from exc
        if "error" in reply:
            raise VisionWorkerError(f"the vision worker failed: {reply['error']}")
        return reply

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()  # end of input: the worker exits
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc.stdout.close()

    def _send(self, item) -> None:
        try:
            pickle.dump(item, self.proc.stdin)
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError) as exc:
            raise VisionWorkerError(f"the vision worker died (exit code {self.proc.poll()})") from exc


def serve(stdin=None, stdout=None) -> None:
    """The worker: (cfg, seed), then frames (seq, pose_B, stamp), one reply each, until end of input
    (default: this process's stdin and stdout, looked up here: a parent without a stdin imports us)."""
    stdin = stdin or sys.stdin.buffer
    stdout = stdout or sys.stdout.buffer
    from gateway.messaging.vision import CameraFrame
    from vision.render import render_frame
    from vision.service import VisionService

    from .camera_feed import CAMERA_EFFECTS

    cfg, seed = pickle.load(stdin)
    vision, effects = VisionService(cfg), CAMERA_EFFECTS
    while True:
        try:
            seq, pose_B, stamp = pickle.load(stdin)
        except EOFError:
            return
        try:
            img = render_frame(cfg, pose_B, np.random.default_rng([seed, seq]), effects)
            h, w = img.shape
            reply = vision.handle(CameraFrame(stamp=stamp, seq=seq, width=w, height=h), img).model_dump()
        except Exception as exc:
            reply = {"error": f"frame {seq}: {type(exc).__name__}: {exc}"}
        pickle.dump(reply, stdout)
        stdout.flush()


if __name__ == "__main__":
    serve()
