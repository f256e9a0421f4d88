"""The camera pose service: frames in, VisionPose out on `cell/<id>/vision/pose`.

Sources: the Zenoh key `cell/<id>/camera/image` (the simulator or a camera driver), a directory of
image files (sorted by name; stamp = file modification time), or an OpenCV capture device. Each
result carries the frame's capture stamp and seq, so the gateway compares it with the planned pose
at the time of the image, not of arrival.

Keeping up: between full solves (every camera.full_solve_every frames, and whenever tracking is
lost) the service tracks from the previous frame, which is about ten times cheaper. Frames arriving
while one is being measured are not queued: only the newest is kept, the others are counted as
dropped, and the next result says `behind: true` (and a warning is logged).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from gateway.config import CellConfig
from gateway.messaging import KeySpace, MessageError, encode, open_session
from gateway.messaging.vision import CameraFrame, VisionPose, decode_frame

from .measure import PoseMeter, PoseResult

log = logging.getLogger("cellgate.vision")
# OpenCV's own warnings (e.g. on an unreadable file) would add lines to our one-line errors.
cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)

IMAGE_SUFFIXES = {".png", ".pgm", ".tif", ".tiff", ".bmp", ".jpg", ".jpeg"}


def read_gray(path: str | Path) -> np.ndarray:
    """An image file as 8-bit grayscale; ValueError (one line) if it cannot be read as one."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: cannot read image (missing, unreadable or not an image file)")
    if img.dtype != np.uint8:
        raise ValueError(f"{path}: image must be 8-bit, got {img.dtype}")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return img


def directory_frames(path: str | Path) -> Iterator[tuple[CameraFrame | None, np.ndarray | None, str]]:
    """(metadata, image, name) of each image file in a directory; image None if unreadable."""
    files = sorted(p for p in Path(path).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    for seq, f in enumerate(files):
        try:
            img = read_gray(f)
        except ValueError as exc:
            log.warning("%s", exc)
            yield None, None, str(exc)
            continue
        meta = CameraFrame(stamp=f.stat().st_mtime, seq=seq, width=img.shape[1], height=img.shape[0])
        yield meta, img, f.name


def capture_frames(device: int | str, stop: threading.Event) -> Iterator[tuple[CameraFrame, np.ndarray]]:
    """Frames of an OpenCV capture device (index or URL), stamped at grab time."""
    cap = cv2.VideoCapture(device)
    if not cap.isOpened():
        raise ValueError(f"cannot open capture device {device!r}")
    seq = 0
    try:
        while not stop.is_set():
            if not cap.grab():
                raise ValueError(f"capture device {device!r} stopped delivering frames")
            stamp = time.time()
            ok, frame = cap.retrieve()
            if not ok:
                continue
            img = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
            yield CameraFrame(stamp=stamp, seq=seq, width=img.shape[1], height=img.shape[0]), img
            seq += 1
    finally:
        cap.release()


class VisionService:
    """Measures frames and builds VisionPose messages; tracking between full solves."""

    def __init__(self, cfg: CellConfig, meter: PoseMeter | None = None):
        self.cfg = cfg
        self.keys = KeySpace(cfg.cell_id)
        self.meter = meter or PoseMeter.from_config(cfg)
        self.since_full = 0
        self.processed = 0
        self.dropped = 0
        self.rejected = 0
        self._behind = False

    def measure(self, img: np.ndarray) -> PoseResult:
        full = self.meter.last is None or self.since_full >= self.cfg.camera.full_solve_every - 1
        if full:
            self.since_full = 0
            return self.meter.measure(img)
        self.since_full += 1
        return self.meter.track(img)

    def handle(self, meta: CameraFrame, img: np.ndarray) -> VisionPose:
        """The pose message for one frame, stamped with the frame's stamp and seq."""
        r = self.measure(img)
        self.processed += 1
        behind, self._behind = self._behind, False
        return VisionPose(
            stamp=meta.stamp,
            seq=meta.seq,
            position_mm=r.position_mm if r.valid else None,
            rpy_deg=r.rpy_deg if r.valid else None,
            valid=r.valid,
            stage=r.stage,
            reason=r.reason,
            residual=r.residual,
            latency_ms=1e3 * (time.time() - meta.stamp),
            behind=behind,
            dropped=self.dropped,
            sigma=r.sigma if r.valid else None,
        )

    def _skipped(self, n: int) -> None:
        self.dropped += n
        self._behind = True
        log.warning("vision service behind the camera: %d frame(s) skipped (%d so far)", n, self.dropped)

    def serve(self, stop: threading.Event, source: str = "zenoh") -> None:
        """Run until `stop`: source "zenoh", a directory path, or "camera:N" / "camera:URL"."""
        with open_session(self.cfg) as session:
            pub = session.declare_publisher(self.keys.vision_pose)

            def publish(meta: CameraFrame, img: np.ndarray) -> None:
                pub.put(encode(self.handle(meta, img)))

            if source == "zenoh":
                self._serve_zenoh(session, stop, publish)
            elif source.startswith("camera:"):
                dev = source.removeprefix("camera:")
                for meta, img in capture_frames(int(dev) if dev.isdigit() else dev, stop):
                    publish(meta, img)
            else:
                for meta, img, _ in directory_frames(source):
                    if stop.is_set():
                        break
                    if meta is not None and img is not None:
                        publish(meta, img)

    def _serve_zenoh(self, session, stop: threading.Event, publish) -> None:
        """Latest-frame-wins: the subscriber callback only stores; this thread measures."""
        latest: list[tuple[CameraFrame, np.ndarray]] = []
        cond = threading.Condition()

        def on_frame(sample) -> None:
            att = sample.attachment
            try:
                meta, img = decode_frame(
                    sample.payload.to_bytes(), att.to_bytes() if att is not None else None
                )
            except MessageError as exc:
                self.rejected += 1
                log.warning("rejected camera frame (%d so far): %s", self.rejected, exc)
                return
            with cond:
                if latest:
                    self._skipped(1)
                    latest.clear()
                latest.append((meta, img))
                cond.notify()

        sub = session.declare_subscriber(self.keys.camera_image, on_frame)
        try:
            while not stop.is_set():
                with cond:
                    if not latest:
                        cond.wait(0.1)
                    if not latest:
                        continue
                    meta, img = latest.pop()
                publish(meta, img)
        finally:
            sub.undeclare()
