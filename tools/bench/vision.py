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

# Run as a script, this file's directory comes first on sys.path and "vision" would be this file.
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(os.path.abspath(__file__))]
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
from vision.render import Effects, plane_of, render_frame  # noqa: E402

DISTANCES = [500.0, 1000.0, 2000.0, 3500.0]
TILTS = [0.0, 2.5, 5.0]
OFFSETS = [0.0, 15.0, 30.0]
NOISES = [1.0, 2.0, 3.0]
BLURS = [0.5, 1.0, 1.5]


def random_pose(cam_distance: float, d: float, offset: float, tilt: float, rng) -> list[float]:
    a, b = rng.uniform(0, 2 * np.pi, 2)
    # Tilt of `tilt` degrees in a random direction: pitch/yaw components (roll is irrelevant).
    return [
        cam_distance - d,
        offset * np.cos(a),
        offset * np.sin(a),
        float(rng.uniform(-180, 180)),
        tilt * np.cos(b),
        tilt * np.sin(b),
    ]


def score(plane, pose, cam) -> dict[str, float]:
    position, _, _ = plane_to_pose_B(plane, cam)
    e = position - np.asarray(pose[:3])
    return {
        "lateral_mm": float(np.hypot(e[1], e[2])),
        "depth_mm": float(abs(e[0])),
        "tilt_deg": axis_angle_deg(R_CB.T @ plane.n, rotation_from_rpy(*pose[3:])[:, 0]),
    }


def summary(rows: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    out = {}
    for key in ("lateral_mm", "depth_mm", "tilt_deg"):
        v = np.array([r[key] for r in rows])
        out[key] = {"rms": round(float(np.sqrt(np.mean(v**2))), 5), "max": round(float(v.max()), 5)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--repeats", type=int, default=3, help="frames per distance x tilt cell (3)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    cfg = load_config(args.config)
    meter = PoseMeter.from_config(cfg)
    cam, tgt = meter.camera, meter.target
    rng = np.random.default_rng(args.seed)

    # Grid: every distance x tilt cell, with offset, noise and blur cycled through their levels.
    frames = []
    i = 0
    for d in DISTANCES:
        for tilt in TILTS:
            for _ in range(args.repeats):
                frames.append((d, OFFSETS[i % 3], tilt, NOISES[(i // 3) % 3], BLURS[(i // 9) % 3], "grid"))
                i += 1
    # The target condition (docs/conventions.md): 2 m or nearer, noise 2, blur 1.
    for d in (500.0, 1000.0, 1500.0, 2000.0):
        for tilt in TILTS:
            for j in range(2):
                frames.append((d, OFFSETS[(j + int(tilt)) % 3], tilt, 2.0, 1.0, "target"))

    rows = []
    t_full = []
    invalid = 0
    for d, off, tilt, noise, blur, group in frames:
        pose = random_pose(cam.distance_mm, d, off, tilt, rng)
        img = render_frame(cfg, pose, rng, Effects(noise=noise, blur=blur))
        t0, c0 = time.perf_counter(), time.process_time()
        r = meter.measure(img)
        t_full.append((1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0)))
        est = meter.measure(img, refine_stage=False)
        if not (r.valid and est.valid):
            invalid += 1
            continue
        rows.append(
            {
                "d": d,
                "group": group,
                "ellipse": score(est.plane, pose, cam),
                "lowrank": score(r.plane, pose, cam),
                "stage": r.stage,
            }
        )

    def side_by_side(sel):
        return {s: summary([r[s] for r in sel]) for s in ("ellipse", "lowrank")} | {"frames": len(sel)}

    grid_rows = [r for r in rows if r["group"] == "grid"]
    target_rows = [r for r in rows if r["group"] == "target"]
    tgt_summary = side_by_side(target_rows)
    result = {
        "camera": {"width": cam.width, "height": cam.height, "fx": cam.fx, "rings_mm": list(tgt.edges_mm)},
        "grid": {
            "distance_mm": DISTANCES,
            "tilt_deg": TILTS,
            "offset_mm": OFFSETS,
            "noise_sigma": NOISES,
            "blur_px": BLURS,
            "frames": len(frames),
            "invalid": invalid,
            "refinement_rejected": sum(r["stage"] != "lowrank" for r in rows),
        },
        "all": side_by_side(grid_rows),
        "by_distance_mm": {
            str(int(d)): side_by_side([r for r in grid_rows if r["d"] == d]) for d in DISTANCES
        },
        "target": {
            "condition": "distance 500-2000 mm, tilt 0-5 deg, offset 0-30 mm, noise 2, blur 1",
            **tgt_summary,
            "met": {
                "tilt_rms_0.02_deg": tgt_summary["lowrank"]["tilt_deg"]["rms"] <= 0.02,
                "centre_rms_0.05_mm": tgt_summary["lowrank"]["lateral_mm"]["rms"] <= 0.05,
            },
        },
        "basin": basin(cfg, meter, rng),
    }
    result["cramer_rao"] = cramer_rao(cfg, meter)
    result["timing_ms"] = timing(cfg, meter, rng, t_full)
    print(json.dumps(result))


def basin(cfg, meter: PoseMeter, rng) -> dict:
    """Largest initial tilt error / centre offset from which refine() still converges, at 2 m."""
    cam, tgt = meter.camera, meter.target
    pose = random_pose(cam.distance_mm, 2000.0, 10.0, 2.0, rng)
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
            s = score(lr.plane, pose, cam)
            ok += s["tilt_deg"] < 0.1 and s["lateral_mm"] < 0.05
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


def cramer_rao(cfg, meter: PoseMeter, sigma: float = 2.0, blur: float = 1.0) -> dict:
    """Noise floor: the Cramer-Rao bound of any unbiased estimator using every pixel, from the
    Fisher information J^T J / sigma^2 of the noise-free image in (x, y, z, pitch, yaw). Rendered
    in a crop around the target (same pixels, shifted principal point) to keep it quick."""
    cam = meter.camera
    out = {}
    for d in (1000.0, 2000.0, 3500.0):
        for tilt in (0.0, 5.0):
            pose = np.array([cam.distance_mm - d, 0.0, 0.0, 0.0, tilt, 0.0])
            half = int(1.3 * meter.target.plate_mm * cam.fx / d) + 12
            crop = Camera(cam.fx, cam.fy, half + 0.5, half + 0.5, 2 * half + 2, 2 * half + 2, cam.distance_mm)
            cols = []
            for i, eps in ((0, 0.5), (1, 0.2), (2, 0.2), (4, 0.2), (5, 0.2)):
                img = []
                for sgn in (1, -1):
                    p = pose.copy()
                    p[i] += sgn * eps
                    img.append(render_frame(cfg, p, None, Effects(noise=0, blur=blur), crop, quantize=False))
                cols.append(((img[0] - img[1]) / (2 * eps)).ravel().astype(np.float64))
            J = np.array(cols).T
            sd = np.sqrt(np.diag(np.linalg.inv(J.T @ J / sigma**2)))
            out[f"{int(d)}mm_tilt{int(tilt)}deg"] = {
                "lateral_mm": round(float(np.hypot(sd[1], sd[2])), 5),
                "depth_mm": round(float(sd[0]), 4),
                "tilt_deg": round(float(np.hypot(sd[3], sd[4])), 4),
            }
    return {"noise_sigma": sigma, "blur_px": blur, "one_sigma": out}


def timing(cfg, meter: PoseMeter, rng, t_full: list[float]) -> dict:
    """Full solve over the grid frames; tracking along a 5 mm/frame approach at 2 m."""
    pose = np.array(random_pose(meter.camera.distance_mm, 2000.0, 5.0, 1.0, rng))
    imgs = []
    for _ in range(21):
        imgs.append((pose.copy(), render_frame(cfg, pose, rng, Effects(noise=2.0, blur=1.0))))
        pose += [5.0, 0.05, -0.05, 0.0, 0.01, -0.01]
    meter.measure(imgs[0][1])
    t_track, errs = [], []
    for p, img in imgs[1:]:
        t0, c0 = time.perf_counter(), time.process_time()
        r = meter.track(img)
        t_track.append((1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0)))
        if r.valid:
            errs.append(score(r.plane, p, meter.camera))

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
        "track_accuracy": summary(errs),
        "target_full_solve_ms": 100,
        "target_track_ms": 10,
    }


if __name__ == "__main__":
    main()
