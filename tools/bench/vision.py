"""Benchmark of the camera pose measurement against ground truth; prints one JSON object.

    python tools/bench/vision.py [--config CFG] [--repeats N] [--seed S]

Renders the target (tools of vision.render) over a grid: camera-target distance 500-3500 mm,
lateral offset up to 30 mm, tilt 0-5 deg (random direction), noise sigma 1-3 grey levels, blur
0.5-1.5 px; every frame at the configured resolution. For each frame the fast estimate (ellipses,
conic pose) and the low-rank refinement are scored side by side: centre error (lateral = in the
target plane's Y-Z of frame B, depth = along X_B) in mm and tilt error (angle between the
measured and the true target axis) in degrees, RMS and worst.
target: the target condition of docs/conventions.md (distance <= 2 m, noise 2, blur 1) and
whether 0.02 deg / 0.05 mm RMS are met. basin: the largest initial tilt error (deg) and centre
offset (px) from which the refinement still converges (to within 0.1 deg and 0.05 mm) at 2 m.
timing_ms: full solve and tracking per frame: wall-clock median and p90, and the process CPU time
(median), which is less disturbed by other load on a shared machine (the 1-minute load average is
printed too); single-threaded BLAS (OPENBLAS/OMP threads = 1).
"""

from __future__ import annotations

import os
import sys

import _isolate  # noqa: F401  (before the packages: this directory off sys.path)

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from gateway.config import load_config  # noqa: E402
from vision.camera import R_CB, Camera, axis_angle_deg, plane_to_pose_B, rotation_from_rpy  # noqa: E402
from vision.lowrank import perturbed, refine  # noqa: E402
from vision.measure import PoseMeter  # noqa: E402
from vision.render import Effects, plane_of, render_frame, target_radius  # noqa: E402

RANGES = [500.0, 1000.0, 1500.0, 2000.0, 2500.0, 3000.0, 3500.0, 4000.0]
COMPONENTS = ("x", "y", "z", "pitch", "yaw")  # frame B; x is the depth (along the camera's axis)


def hard_pose(cam_distance: float, d: float, rng) -> list[float]:
    """Lateral offset up to 20 mm, tilt up to 3 deg (random direction), roll up to 10 deg."""
    a, b = rng.uniform(0, 2 * np.pi, 2)
    off, tilt = 20.0 * np.sqrt(rng.uniform()), 3.0 * rng.uniform()
    roll = float(rng.uniform(-10, 10))
    return [cam_distance - d, off * np.cos(a), off * np.sin(a), roll, tilt * np.cos(b), tilt * np.sin(b)]


def hard_effects(cfg, rng, supersample: int = Effects.supersample) -> Effects:
    """10 % light gradient, clutter around the plate, up to a quarter of the rings occluded, defocus
    (blur up to 1.5 x the configured one), the configured noise; edge pixels anti-aliased with
    supersample x supersample rays (a coarser renderer than the camera's area integration)."""
    return Effects(
        supersample=supersample,
        noise=cfg.camera.noise_grey,
        blur=cfg.camera.blur_px * float(rng.uniform(1.0, 1.5)),
        gradient=0.1,
        clutter=12,
        occlusion=float(rng.uniform(0.0, 0.25)),
    )


def errors(result, pose) -> tuple[np.ndarray, np.ndarray] | None:
    """(error, sigma) of x, y, z (mm), pitch, yaw (deg) of a measured pose, or None."""
    if not result.valid or result.sigma is None:
        return None
    got = np.array([*result.position_mm, *result.rpy_deg[1:]])
    sigma = np.array([*result.sigma["position_mm"], *result.sigma["rpy_deg"][1:]])
    return got - np.array([*pose[:3], *pose[4:]]), sigma


def row_summary(rows: list[tuple[np.ndarray, np.ndarray]]) -> dict:
    """RMS per axis (tilt: pitch and yaw pooled; lateral: y and z pooled), depth, and the mean
    squared normalized error over all five components."""
    if not rows:
        return {"frames": 0}
    e = np.array([r[0] for r in rows])
    z = np.array([r[0] / r[1] for r in rows])
    return {
        "frames": len(rows),
        "tilt_deg": round(float(np.sqrt(np.mean(e[:, 3:] ** 2))), 5),
        "tilt_max_deg": round(float(np.max(np.abs(e[:, 3:]))), 5),
        "lateral_mm": round(float(np.sqrt(np.mean(e[:, 1:3] ** 2))), 5),
        "depth_mm": round(float(np.sqrt(np.mean(e[:, 0] ** 2))), 4),
        "nees": round(float(np.mean(z**2)), 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--images", type=int, default=3, help="hard images per range (3)")
    ap.add_argument("--ranges", type=float, nargs="+", default=RANGES, help="camera-target distances, mm")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument(
        "--supersample",
        type=int,
        default=Effects.supersample,
        help=f"rays per pixel side on edge pixels ({Effects.supersample}); 4 renders edges as coarsely as "
        "a simple supersampling renderer, whose aliasing the estimator sees as model error",
    )
    ap.add_argument("--basin", action="store_true", help="also measure the low-rank basin at 2 m (slow)")
    ap.add_argument("--table", action="store_true", help="print the range table before the JSON object")
    args = ap.parse_args()
    if args.images < 1:
        ap.error(f"--images must be >= 1, got {args.images}")
    if not 1 <= args.supersample <= 64:
        ap.error(f"--supersample must be 1..64, got {args.supersample}")
    cfg = load_config(args.config)
    meter = PoseMeter.from_config(cfg)
    cam = meter.camera
    rng = np.random.default_rng(args.seed)

    table = []
    t_full, t_track = [], []
    for d in args.ranges:
        full, tracked, invalid = [], [], 0
        for _ in range(args.images):
            pose = hard_pose(cam.distance_mm, d, rng)
            fx = hard_effects(cfg, rng, args.supersample)
            t0, c0 = time.perf_counter(), time.process_time()
            r = meter.measure(render_frame(cfg, pose, rng, fx))
            t_full.append((1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0)))
            # The next frame, 100 ms later on a 20 mm/s approach with a slow turn: tracked.
            nxt = list(np.add(pose, [2.0, 0.05, -0.05, 0.0, 0.01, -0.01]))
            t0, c0 = time.perf_counter(), time.process_time()
            tr = meter.track(render_frame(cfg, nxt, rng, fx))
            t_track.append((1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0)))
            e_full, e_track = errors(r, pose), errors(tr, nxt)
            invalid += (e_full is None) + (e_track is None)
            if e_full is not None:
                full.append(e_full)
            if e_track is not None and tr.stage == "track":
                tracked.append(e_track)
        bound = cramer_rao(cfg, meter, d)
        table.append(
            {
                "range_mm": d,
                "bound": bound,
                "full": row_summary(full),
                "track": row_summary(tracked),
                "invalid": invalid,
            }
        )
        for stage in ("full", "track"):
            row = table[-1][stage]
            if row["frames"]:
                row["tilt_over_bound"] = round(row["tilt_deg"] / bound["tilt_deg"], 2)
    result = {
        "camera": {
            "width": cam.width,
            "height": cam.height,
            "fx": cam.fx,
            "rings_mm": list(meter.target.edges_mm),
        },
        "images": {
            "per_range": args.images,
            "pose": "lateral offset <= 20 mm, tilt <= 3 deg, roll <= 10 deg",
            "effects": f"noise {cfg.camera.noise_grey} grey, blur {cfg.camera.blur_px:g}-"
            f"{1.5 * cfg.camera.blur_px:g} px, gradient 10 %, clutter 12, occlusion <= 25 % of the plate",
            "supersample": args.supersample,
        },
        "ranges": table,
        "met": {
            "within_2x_bound": all(
                row[s].get("tilt_over_bound", np.inf) <= 2.0 for row in table for s in ("full", "track")
            ),
            "nees_0.7_1.5": all(
                0.7 <= row[s].get("nees", 0) <= 1.5 for row in table for s in ("full", "track")
            ),
        },
        "timing_ms": timing(t_full, t_track),
    }
    if args.basin:
        result["basin"] = basin(cfg, meter, rng)
    if args.table:
        print_table(table)
    print(json.dumps(result))


def print_table(table: list[dict]) -> None:
    """The range table on stderr: tilt per axis (deg), lateral per axis and depth (mm), NEES."""
    cols = [
        ("range", lambda r: f"{r['range_mm']:.0f}"),
        ("bound", lambda r: f"{r['bound']['tilt_deg']:.4f}"),
        ("full", lambda r: _cell(r["full"], "tilt_deg", ".4f")),
        ("track", lambda r: _cell(r["track"], "tilt_deg", ".4f")),
        ("full/bnd", lambda r: _cell(r["full"], "tilt_over_bound", ".2f")),
        ("track/bnd", lambda r: _cell(r["track"], "tilt_over_bound", ".2f")),
        ("lat bnd", lambda r: f"{r['bound']['lateral_mm']:.5f}"),
        ("lat full", lambda r: _cell(r["full"], "lateral_mm", ".5f")),
        ("lat track", lambda r: _cell(r["track"], "lateral_mm", ".5f")),
        ("dep bnd", lambda r: f"{r['bound']['depth_mm']:.4f}"),
        ("dep full", lambda r: _cell(r["full"], "depth_mm", ".4f")),
        ("dep track", lambda r: _cell(r["track"], "depth_mm", ".4f")),
        ("NEES full", lambda r: _cell(r["full"], "nees", ".2f")),
        ("NEES track", lambda r: _cell(r["track"], "nees", ".2f")),
    ]
    print("tilt per axis (deg), lateral per axis and depth (mm); bound = Cramer-Rao 1-sigma", file=sys.stderr)
    print(" ".join(f"{name:>10}" for name, _ in cols), file=sys.stderr)
    for row in table:
        print(" ".join(f"{cell(row):>10}" for _, cell in cols), file=sys.stderr)


def _cell(stats: dict, key: str, fmt: str) -> str:
    return format(stats[key], fmt) if key in stats else "-"


def basin(cfg, meter: PoseMeter, rng) -> dict:
    """Largest initial tilt error / centre offset from which refine() still converges, at 2 m."""
    cam, tgt = meter.camera, meter.target
    pose = hard_pose(cam.distance_mm, 2000.0, rng)
    img = render_frame(cfg, pose, rng, Effects(noise=2.0, blur=1.0))
    truth = plane_of(pose, cam)

    def converges(p) -> bool:
        ok = 0
        for a in np.linspace(0, 2 * np.pi, 4, endpoint=False):
            q = np.array(p, float)
            q[:2] = np.hypot(*p[:2]) * np.array([np.cos(a), np.sin(a)])
            q[2:] = np.hypot(*p[2:]) * np.array([np.cos(a), np.sin(a)])
            try:
                lr = refine(img, perturbed(truth, q, cam), tgt, cam, n_angles=meter.n_angles, max_outer=15)
            except ValueError:
                continue
            position, _, _ = plane_to_pose_B(lr.plane, cam)
            lateral = np.hypot(*(position[1:] - pose[1:3]))
            tilt = axis_angle_deg(R_CB.T @ lr.plane.n, rotation_from_rpy(*pose[3:])[:, 0])
            ok += tilt < 0.1 and lateral < 0.05
        return ok == 4

    tilt_ok = 0.0
    for t in (0.25, 0.5, 1.0, 2.0, 3.0, 5.0, 8.0, 12.0):
        if not converges([np.radians(t), 0, 0, 0]):
            break
        tilt_ok = t
    off_ok = 0.0
    for o in (0.5, 1.0, 2.0, 3.0, 5.0, 8.0, 12.0):
        if not converges([0, 0, o, 0]):
            break
        off_ok = o
    return {
        "distance_mm": 2000.0,
        "max_initial_tilt_deg": tilt_ok,
        "max_initial_offset_px": off_ok,
        "criterion": "4 of 4 directions end within 0.1 deg and 0.05 mm",
    }


def cramer_rao(cfg, meter: PoseMeter, d: float, tilt: float = 1.5) -> dict:
    """Noise floor at range d: the Cramer-Rao bound of an unbiased estimator, from the Fisher
    information J^T J / sigma^2 of the noise-free rendered image (the renderer's derivatives, by
    central differences) in (x, y, z, pitch, yaw), at the configured noise and blur, known light,
    a tilt of `tilt` deg (the RMS tilt of the bench's poses). Only pixels of the sensor inside the
    outer ring's band count: the plate's rim borders on the scene, which no estimator can trust. Rendered in a
    crop around the target (same pixels, shifted principal point) to keep it quick."""
    cam, tgt = meter.camera, meter.target
    sigma, blur = cfg.camera.noise_grey, cfg.camera.blur_px
    pose = np.array([cam.distance_mm - d, 0.0, 0.0, 0.0, tilt / np.sqrt(2), tilt / np.sqrt(2)])
    half = int(1.3 * tgt.plate_mm * cam.fx / d) + 12
    crop = Camera(cam.fx, cam.fy, half + 0.5, half + 0.5, 2 * half + 2, 2 * half + 2, cam.distance_mm)
    v, u = np.mgrid[0 : crop.height, 0 : crop.width].astype(float)
    rho = target_radius(plane_of(pose, crop), crop, u, v)
    # ... and only the sensor's own pixels (at near range the outer rings leave it)
    us, vs = u - crop.cx + cam.cx, v - crop.cy + cam.cy  # the crop's pixels on the sensor
    on_sensor = (us >= 0) & (us <= cam.width - 1) & (vs >= 0) & (vs <= cam.height - 1)
    used = ((rho < 0.5 * (tgt.edges[-1] + tgt.plate_mm)) & on_sensor).ravel()
    fx = Effects(noise=0, blur=blur, supersample=16 if d >= 1500 else 8)  # 8: quick at near range
    cols = []
    # Steps that move the outer ring by about half a pixel: the supersampled coverage of a smaller
    # move is quantized, and its noise would count as information.
    mm_per_px = d / cam.fx
    ring_px = tgt.edges[-1] / mm_per_px
    tilt_step = float(np.degrees(0.5 / ring_px))
    steps = (0.5 * d / ring_px, 0.5 * mm_per_px, 0.5 * mm_per_px, tilt_step, tilt_step)
    for i, eps in zip((0, 1, 2, 4, 5), steps, strict=True):
        img = []
        for sgn in (1, -1):
            p = pose.copy()
            p[i] += sgn * eps
            img.append(render_frame(cfg, p, None, fx, crop, quantize=False))
        cols.append(((img[0] - img[1]) / (2 * eps)).ravel()[used].astype(np.float64))
    J = np.array(cols).T
    sd = np.sqrt(np.diag(np.linalg.inv(J.T @ J / sigma**2)))
    return {
        "tilt_deg": round(float(np.sqrt(np.mean(sd[3:] ** 2))), 5),
        "lateral_mm": round(float(np.sqrt(np.mean(sd[1:3] ** 2))), 6),
        "depth_mm": round(float(sd[0]), 5),
    }


def timing(t_full: list, t_track: list) -> dict:
    """Wall-clock median and p90, and the process CPU time (median), of the bench's frames."""

    def stats(v):
        wall, cpu = np.array(v).T
        return {
            "median": round(float(np.median(wall)), 2),
            "p90": round(float(np.percentile(wall, 90)), 2),
            "cpu_median": round(float(np.median(cpu)), 2),
        }

    return {
        "full_solve": stats(t_full),
        "track": stats(t_track),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "target_full_solve_ms": 100,
        "target_track_ms": 10,
    }


if __name__ == "__main__":
    main()
