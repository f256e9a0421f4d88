"""The staged pose measurement: fast ellipse estimate -> low-rank refinement (or tracking) -> a
model-based fit on the pixels, which gives the pose its 1-sigma uncertainty.

`measure(img)` returns a PoseResult, never raises for a bad image: an image without a usable
target is `valid = False` with a one-line `reason`, and no pose is guessed (position/rpy None).
The pose is the target's in frame B; roll about the target's own axis is not measurable from a
rotationally symmetric target and is reported as None.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gateway.config import CellConfig

from .camera import Camera, PlanePose, plane_to_pose_B
from .ellipse import TargetNotFound, estimate
from .lowrank import refine, track
from .pixelfit import PixelFit, fit_pixels, pose_vector
from .target import RingTarget

# Acceptance thresholds (why: beyond these the image is not the target we know).
MIN_VISIBLE = 0.7  # share of the ring-edge profiles that must be found (occlusion)
MAX_EDGE_RMS_PX = 0.3  # RMS distance of edge points to their conics
MAX_RANK_RESIDUAL = 0.1  # RMS inlier residual of the unfolded target, in units of its contrast
MAX_SPARSE = 0.3  # share of unfolded samples that may be outliers (occlusion, clutter)
MAX_REFINE_JUMP_PX = 3.0  # refinement moving the centre further than this from stage 1: rejected
MAX_REFINE_JUMP_DEG = 1.0
MAX_PIXEL_OUTLIERS = 0.5  # share of the pixel fit's candidate pixels it may set aside
MAX_TRACK_PIXEL_JUMP_PX = 1.5  # the pixel fit may move a tracked pose this far (the tracker's own error)


@dataclass
class PoseResult:
    valid: bool
    stage: str  # "ellipse", "lowrank", "track" or "none"
    reason: str = ""
    position_mm: list[float] | None = None
    rpy_deg: list[float | None] | None = None
    residual: float | None = None  # stage 1: edge RMS px; stage 2/3: relative rank residual
    # 1-sigma in frame B: {"position_mm": [sx, sy, sz], "rpy_deg": [None, s_pitch, s_yaw]}
    sigma: dict[str, list[float | None]] | None = None
    centre_px: list[float] | None = None
    plane: PlanePose | None = field(default=None, repr=False)
    timing_ms: dict[str, float] = field(default_factory=dict)
    details: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "position_mm": self.position_mm,
            "rpy_deg": self.rpy_deg,
            "valid": self.valid,
            "stage": self.stage,
            "reason": self.reason,
            "residual": self.residual,
            "sigma": self.sigma,
            "centre_px": self.centre_px,
            "timing_ms": {k: round(v, 3) for k, v in self.timing_ms.items()},
            **self.details,
        }


def invalid(reason: str, **timing: float) -> PoseResult:
    return PoseResult(False, "none", reason, timing_ms=dict(timing))


class PoseMeter:
    """Measures the target pose in images of one camera; keeps the last pose for tracking."""

    def __init__(
        self,
        camera: Camera,
        target: RingTarget,
        n_angles: int = 512,
        track_angles: int = 128,
        blur_px: float = 1.0,
    ):
        self.camera = camera
        self.target = target
        self.targets = target.nested()  # the whole target first, then its inner ones (near range)
        self.blur_px = blur_px  # starting value of the pixel fit's blur (it fits its own)
        self.last_blur: float | None = None
        self.n_angles = n_angles
        self.track_angles = track_angles
        self.last: PlanePose | None = None
        self.velocity: np.ndarray | None = None  # centre motion per tracked frame, camera frame (mm)

    @classmethod
    def from_config(cls, cfg: CellConfig) -> PoseMeter:
        return cls(Camera.from_config(cfg), RingTarget.from_config(cfg), blur_px=cfg.camera.blur_px)

    def _result(
        self, plane: PlanePose, stage: str, residual: float, fit: PixelFit | None = None, **extra
    ) -> PoseResult:
        position, pitch, yaw = plane_to_pose_B(plane, self.camera)
        sigma = None
        if fit is not None:
            position_s, rpy_s = fit.pose_sigma(self.camera)
            # A pose the pixel fit did not move to: its distance from the fit counts as error too.
            gap = pose_vector(fit.plane, self.camera) - pose_vector(plane, self.camera)
            s = np.hypot([*position_s, *rpy_s[1:]], gap)
            if np.all(np.isfinite(s)) and np.all(s > 0):
                sigma = {
                    "position_mm": [float(v) for v in s[:3]],
                    "rpy_deg": [None, float(s[3]), float(s[4])],
                }
        return PoseResult(
            True,
            stage,
            position_mm=[float(v) for v in position],
            rpy_deg=[None, pitch, yaw],
            residual=residual,
            sigma=sigma,
            centre_px=[float(v) for v in self.camera.project(plane.X0)],
            plane=plane,
            **extra,
        )

    def _fit_pixels(self, img: np.ndarray, plane: PlanePose, iterations: int) -> PixelFit | None:
        # Every ring's pixels that are in the image, also at near range where stages 1 and 2 use
        # an inner target: partial outer rings still carry most of the tilt information.
        # Start from the blur the last fit measured (the optics change slowly), less the pixel's area.
        blur = (
            self.blur_px if self.last_blur is None else float(np.sqrt(max(self.last_blur**2 - 1 / 12, 0.0)))
        )
        try:
            fit = fit_pixels(img, plane, self.target, self.camera, blur, iterations)
        except (ValueError, np.linalg.LinAlgError):
            return None
        if iterations and fit.converged:
            self.last_blur = fit.blur_px
        return fit

    def _moved(self, a: PlanePose, b: PlanePose) -> tuple[float, float]:
        """Distance between two poses: centre image (px) and normal (deg)."""
        jump_px = float(np.linalg.norm(self.camera.project(a.X0) - self.camera.project(b.X0)))
        jump_deg = float(np.degrees(np.arccos(np.clip(a.n @ b.n, -1, 1))))
        return jump_px, jump_deg

    def _pixel_stage(self, img, start: PlanePose, anchor: PlanePose, max_px: float, iterations: int):
        """The pixel fit from `start`, or None when it fails, sets too many pixels aside, or moves the
        centre's image more than `max_px` from `anchor` (the tilt is the fit's to decide)."""
        fit = self._fit_pixels(img, start, iterations)
        if fit is None or not np.all(np.isfinite(fit.cov)) or fit.outliers > MAX_PIXEL_OUTLIERS:
            return None
        return fit if self._moved(fit.plane, anchor)[0] <= max_px else None

    @staticmethod
    def _pixel_details(fit: PixelFit | None) -> dict[str, Any]:
        if fit is None or fit.iterations == 0:
            return {"refined": "none"}
        return {
            "refined": "pixels",
            "noise_grey": round(fit.noise, 3),
            "blur_px": round(fit.blur_px, 3),
            "pixel_outliers": round(fit.outliers, 4),
        }

    def check_image(self, img: Any, contrast: bool = True) -> str | None:
        """Why the image cannot be measured, or None (`contrast`: also scan it for emptiness)."""
        cam = self.camera
        if not isinstance(img, np.ndarray) or img.ndim != 2:
            shape = getattr(img, "shape", None)
            return f"image must be a 2-D grayscale array, got {type(img).__name__} {shape}"
        if img.shape != (cam.height, cam.width):
            return f"image is {img.shape[1]}x{img.shape[0]} px, the camera is {cam.width}x{cam.height}"
        if img.dtype != np.uint8:
            return f"image must be 8-bit, got {img.dtype}"
        if contrast and int(img.max()) - int(img.min()) < 30:
            return "image is empty (no contrast)"
        return None

    def _target_at(self, plane: PlanePose) -> RingTarget | None:
        """The largest of the nested targets whose outer ring is in the image at this pose."""
        return next((t for t in self.targets if self._rings_inside(plane, t)), None)

    def _rings_inside(self, plane: PlanePose, target: RingTarget) -> bool:
        phi = np.linspace(0, 2 * np.pi, 64, endpoint=False)
        uv = self.camera.project(plane.points(np.full_like(phi, target.edges[-1]), phi))
        m = 3.0
        return bool(
            np.all((uv[:, 0] > m) & (uv[:, 1] > m))
            and np.all((uv[:, 0] < self.camera.width - 1 - m) & (uv[:, 1] < self.camera.height - 1 - m))
        )

    def measure(self, img: Any, refine_stage: bool = True) -> PoseResult:
        """Full solve: stage 1 (ellipses, conic pose) then stage 2 (low-rank refinement)."""
        t0 = time.perf_counter()
        self.velocity = None
        why = self.check_image(img)
        if why:
            return invalid(why)
        try:
            est = estimate(img, self.target, self.camera)
        except TargetNotFound as exc:
            self.last = None
            return invalid(str(exc), ellipse=1e3 * (time.perf_counter() - t0))
        t1 = time.perf_counter()
        timing = {"ellipse": 1e3 * (t1 - t0)}
        target = self._target_at(est.plane)
        if target is None:
            self.last = None
            return invalid("target cut off by the image border", **timing)
        if target is not self.target:  # near range: stage 1 again on the rings inside the image
            try:
                est = estimate(img, target, self.camera)
            except TargetNotFound as exc:
                self.last = None
                return invalid(f"{exc} (inner {len(target.edges)} ring edges)", **timing)
            if not self._rings_inside(est.plane, target):
                self.last = None
                return invalid("target cut off by the image border", **timing)
            t1 = time.perf_counter()
            timing["ellipse"] = 1e3 * (t1 - t0)
        if est.visible_fraction < MIN_VISIBLE:
            self.last = None
            return invalid(
                f"target occluded: only {100 * est.visible_fraction:.0f}% of ring edges visible", **timing
            )
        if est.residual_px > MAX_EDGE_RMS_PX:
            self.last = None
            return invalid(f"ring edges do not fit ellipses (RMS {est.residual_px:.2f} px)", **timing)
        details = {
            "target_edges": len(target.edges),
            "edges_used": len(est.edges),
            "visible_fraction": round(est.visible_fraction, 4),
            "ellipse_centre_uncorrected_px": [float(v) for v in est.naive_centre_px],
        }
        stage1 = self._result(est.plane, "ellipse", est.residual_px, timing_ms=timing, details=details)
        if not refine_stage:
            self.last = est.plane
            return stage1
        lr = refine(img, est.plane, target, self.camera, n_angles=self.n_angles)
        t2 = time.perf_counter()
        timing["lowrank"] = 1e3 * (t2 - t1)
        details |= {"iterations": lr.iterations, "sparse_fraction": round(lr.sparse_fraction, 4)}
        jump_px, jump_deg = self._moved(lr.plane, est.plane)
        lr_ok = not (
            not lr.converged
            or lr.rank_residual > MAX_RANK_RESIDUAL
            or lr.sparse_fraction > MAX_SPARSE
            or jump_px > MAX_REFINE_JUMP_PX
            or jump_deg > MAX_REFINE_JUMP_DEG
        )
        # The pixel fit is the maximum-likelihood arbiter: from the low-rank pose, and also from the
        # ellipse pose when the two disagree (near head-on the conic normal can be degrees off, and
        # the low-rank step that fixes it is then refused as a jump); the lower residual wins.
        starts = [lr.plane] if lr_ok else [est.plane, lr.plane]
        tries = (self._pixel_stage(img, p, est.plane, MAX_REFINE_JUMP_PX, 6) for p in starts)
        fits = [f for f in tries if f]
        fit = min(fits, key=lambda f: f.noise) if fits else None
        timing["pixels"] = 1e3 * (time.perf_counter() - t2)
        details |= self._pixel_details(fit)
        if not lr_ok and fit is None:
            stage1.reason = (
                f"low-rank refinement rejected (converged={lr.converged}, residual {lr.rank_residual:.3f}, "
                f"moved {jump_px:.2f} px / {jump_deg:.2f} deg); ellipse estimate reported"
            )
            self.last = est.plane
            return stage1
        if fit is None:
            # The pose stays the low-rank one; its sigma comes from the pixels at that pose.
            fit = self._fit_pixels(img, lr.plane, 0)
            plane = lr.plane
        else:
            plane = fit.plane
        self.last = plane
        return self._result(plane, "lowrank", lr.rank_residual, fit, timing_ms=timing, details=details)

    def track(self, img: Any) -> PoseResult:
        """Tracking: refine from the previous frame's pose (no detection); full solve if none or lost."""
        if self.last is None:
            return self.measure(img)
        t0 = time.perf_counter()
        lr, target = None, None
        why = self.check_image(img, contrast=False)  # an empty frame fails the match residual
        if why:
            return invalid(why)
        try:
            # Constant-velocity prediction: the tracker's basin is a few pixels, a fast axis moves
            # the target that far between frames.
            start = self.last
            if self.velocity is not None:
                start = PlanePose(start.X0 + self.velocity, start.n, start.e1, start.e2)
            target = self._target_at(start)
            if target is not None:
                lr = track(img, start, target, self.camera, n_angles=self.track_angles)
        except ValueError:
            lr = None
        dt = 1e3 * (time.perf_counter() - t0)
        if (
            lr is None
            or lr.rank_residual > MAX_RANK_RESIDUAL
            or lr.sparse_fraction > MAX_SPARSE
            or not self._rings_inside(lr.plane, target)
        ):
            previous = self.last
            result = self.measure(img)
            result.details["track_lost"] = True
            if result.valid and result.plane is not None:
                self.velocity = result.plane.X0 - previous.X0
            return result
        t1 = time.perf_counter()
        fit = self._pixel_stage(img, lr.plane, lr.plane, MAX_TRACK_PIXEL_JUMP_PX, 3)
        plane = lr.plane if fit is None else fit.plane
        if fit is None:
            fit = self._fit_pixels(img, lr.plane, 0)
        self.velocity = plane.X0 - self.last.X0
        self.last = plane
        return self._result(
            plane,
            "track",
            lr.rank_residual,
            fit,
            timing_ms={"track": dt, "pixels": 1e3 * (time.perf_counter() - t1)},
            details={
                "target_edges": len(target.edges),
                "iterations": lr.iterations,
                "sparse_fraction": round(lr.sparse_fraction, 4),
            }
            | self._pixel_details(fit),
        )
