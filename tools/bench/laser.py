"""Benchmark of laser calibration and normal measurement against simulated truth; prints one JSON object.

    python tools/bench/laser.py [--config CFG] [--trials N] [--samples N] [--seed S]

calibration: for 6, 12, 30 and 60 planned plate poses, `trials` simulated rigs (the nominal layout
with random mounting errors from laser.sim), laser-tracker noise 5 um on the plane distance and
0.005 deg on its normal, sensor noise from laser.sim: error of the spot at the working stand-off
(um, 3-D) and of the beam direction (deg), RMS and max over sensors and trials, for `lsq` (limits
relaxed so that it always answers; `refused` counts how often the default limits would refuse) and
for `paper6` (the first six poses).
normal: `rigs` simulated rigs, each calibrated from 30 poses; panels flat, R 2000, 500, 200 mm, spherical and
cylindrical (convex toward the tool), tilt uniform in 0-10 deg at a random azimuth, working
stand-off +-2 mm, sensor noise 0.1, 0.5, 1, 2 um; the error of each method's normal against the
true normal at the drilling point: RMS, p99 and max (deg). `radius` knows the panel's radius (and
the cylinder's axis) from CAD; `radius_cad_5pct_3deg` is the same with CAD 5% off in radius and
3 deg off in the cylinder's axis. targets: the project's targets (docs/conventions.md) and
whether each is met.
calibration_30_linearity_0.02pct_fso: the 30-pose calibration again with the sensors' linearity
error (+-0.02% FSO, uncorrected) added to the readings.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import _isolate  # noqa: F401  (before the packages: this directory off sys.path)
import numpy as np
from scipy.spatial.transform import Rotation

from gateway.config import load_config
from gateway.config.laser import CalibrationLimitsConfig, PanelConfig
from vision.laser.calibration import CalibrationRefused, calibrate
from vision.laser.normal import METHODS, NormalEstimator
from vision.laser.planner import plan_poses
from vision.laser.sensors import SensorArray, SimulatedSensors
from vision.laser.sim import simulate_planes
from vision.laser.surfaces import Surface, facing_pose

POSES = (6, 12, 30, 60)
RADII = (None, 2000.0, 500.0, 200.0)
NOISE_UM = (0.1, 0.5, 1.0, 2.0)
TRACKER_MM, TRACKER_DEG = 0.005, 0.005
CAD_ERR = "radius_cad_5pct_3deg"  # the radius method when CAD is 5% off in radius and 3 deg in axis
SKEW = Rotation.from_euler("z", 3.0, degrees=True)
LINEARITY = 0.0002  # +-0.02% FSO, the paper's figure for Keyence LK sensors
RELAXED = CalibrationLimitsConfig(
    min_poses=6,
    min_tilt_deg=0.01,
    min_standoff_mm=0.01,
    max_condition=1e12,
    max_rms_mm=1.0,
    max_direction_sigma_deg=90.0,
    max_spot_sigma_mm=1e3,
    max_norm_error=0.9,
)


def _working(sensors: SensorArray, standoff: float) -> np.ndarray:
    rot, t = facing_pose(standoff)
    return Surface.plate(rotation=rot, translation=t).intersect(sensors.origins, sensors.directions)


def _cal_errors(cal_sensors: SensorArray, truth: SensorArray, working) -> tuple[np.ndarray, np.ndarray]:
    spot = np.linalg.norm(cal_sensors.spots(working) - truth.spots(working), axis=1)
    u = cal_sensors.directions / np.linalg.norm(cal_sensors.directions, axis=1, keepdims=True)
    return spot, np.degrees(np.arccos(np.clip(np.sum(u * truth.directions, axis=1), -1.0, 1.0)))


def _stats(values, scale=1.0) -> dict:
    v = np.asarray(values, float) * scale
    return {"rms": float(np.sqrt(np.mean(v * v))), "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def bench_calibration(laser, trials: int, rng, poses=POSES) -> dict:
    nominal = SensorArray.nominal(laser)
    out = {}
    for n in poses:
        plan = plan_poses(nominal, n, working_standoff_mm=laser.standoff_mm)
        res = {"lsq": ([], []), "paper6": ([], [])}
        refused = 0
        for _ in range(trials):
            truth = nominal.perturbed(laser.sim.mounting_mm, laser.sim.mounting_deg, rng)
            sim = SimulatedSensors(truth, laser.sim.noise_mm, laser.sim.linearity_fso, rng)
            data = simulate_planes(sim, plan.poses, TRACKER_MM, TRACKER_DEG, rng)
            working = _working(truth, laser.standoff_mm)
            try:
                calibrate(data, truth.range_mm, "lsq", laser.calibration_limits, working)
            except CalibrationRefused:
                refused += 1
            for method in res:
                cal = calibrate(data, truth.range_mm, method, RELAXED, working)
                spot, ang = _cal_errors(cal.sensors, truth, working)
                res[method][0].extend(spot)
                res[method][1].extend(ang)
        out[str(n)] = {
            m: {"spot_um": _stats(s, 1000.0), "direction_deg": _stats(a)} for m, (s, a) in res.items()
        }
        out[str(n)]["lsq"]["refused_by_default_limits"] = refused
        out[str(n)]["predicted"] = {
            "spot_um": plan.spot_sigma_mm * 1000.0,
            "direction_deg": plan.direction_sigma_deg,
        }
    return out


def _rig(laser, nominal, rng):
    """A simulated rig (mounting errors) and its 30-pose calibration."""
    truth = nominal.perturbed(laser.sim.mounting_mm, laser.sim.mounting_deg, rng)
    sim = SimulatedSensors(truth, laser.sim.noise_mm, 0.0, rng)
    plan = plan_poses(nominal, 30, working_standoff_mm=laser.standoff_mm)
    data = simulate_planes(sim, plan.poses, TRACKER_MM, TRACKER_DEG, rng)
    working = _working(nominal, laser.standoff_mm)
    return truth, calibrate(data, truth.range_mm, "lsq", laser.calibration_limits, working)


def bench_normals(cfg, samples: int, rigs: int, rng) -> dict:
    laser = cfg.laser
    nominal = SensorArray.nominal(laser)
    calibrated = [_rig(laser, nominal, rng) for _ in range(rigs)]
    out: dict = {}
    for shape in ("sphere", "cylinder"):
        for radius in RADII:
            if radius is None and shape == "cylinder":
                continue
            name = "flat" if radius is None else f"{shape}_{radius:g}"
            errs = {m: [] for m in (*METHODS, CAD_ERR)}
            for (truth, cal), noise_um, _ in itertools.product(calibrated, NOISE_UM, range(samples)):
                reader = SimulatedSensors(truth, noise_um / 1000.0, 0.0, rng)
                tilt, az = rng.uniform(0.0, 10.0), rng.uniform(0.0, 360.0)
                rot, t = facing_pose(laser.standoff_mm + rng.uniform(-2.0, 2.0), tilt, az)
                if radius is None:
                    surf = Surface.plate(rotation=rot, translation=t)
                    panel = cad = PanelConfig(shape="sphere", radius_mm=1e9)
                else:
                    surf = getattr(Surface, shape)(radius, rotation=rot, translation=t)
                    axis = rot.apply([1.0, 0, 0])
                    panel = PanelConfig(shape=shape, radius_mm=radius, axis=list(axis))
                    cad = PanelConfig(shape=shape, radius_mm=1.05 * radius, axis=list(SKEW.apply(axis)))
                true_n = surf.normal_at(surf.drill_point())
                readings = reader.read(surf)
                for label, m, p in [*((m, m, panel) for m in METHODS), (CAD_ERR, "radius", cad)]:
                    est = NormalEstimator(cal.sensors, m, laser.mls_scale_mm, p).estimate(readings)
                    errs[label].append(np.degrees(np.arccos(min(1.0, float(est.normal @ true_n)))))
            out[name] = {m: _stats(e) for m, e in errs.items()}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--trials", type=int, default=20, help="simulated rigs per pose count")
    ap.add_argument("--samples", type=int, default=15, help="panel poses per rig, radius and noise level")
    ap.add_argument("--rigs", type=int, default=4, help="simulated, calibrated rigs for the normals")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    cfg = load_config(args.config)
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    cal = bench_calibration(cfg.laser, args.trials, rng)
    # The same at 30 poses with the sensors' +-0.02% FSO linearity error left uncorrected.
    lin_laser = cfg.laser.model_copy(
        update={"sim": cfg.laser.sim.model_copy(update={"linearity_fso": LINEARITY})}
    )
    lin = bench_calibration(lin_laser, max(args.trials // 2, 1), rng, poses=(30,))["30"]
    t1 = time.perf_counter()
    normal = bench_normals(cfg, args.samples, args.rigs, rng)
    t2 = time.perf_counter()
    c30 = cal["30"]["lsq"]
    ge500 = [k for k in normal if k == "flat" or float(k.split("_")[1]) >= 500]
    r200 = [k for k in normal if k.endswith("_200")]
    targets = {
        "calibration_30_poses": {
            "spot_um_rms": c30["spot_um"]["rms"],
            "direction_deg_rms": c30["direction_deg"]["rms"],
            "met": c30["spot_um"]["rms"] <= 10.0 and c30["direction_deg"]["rms"] <= 0.1,
        },
        "normal_rms_0.02deg_radius_ge_500": {
            m: {"worst_rms": max(normal[k][m]["rms"] for k in ge500)} for m in METHODS
        },
        "normal_rms_0.05deg_radius_200": {
            m: {"worst_rms": max(normal[k][m]["rms"] for k in r200)} for m in METHODS
        },
    }
    for m in METHODS:
        targets["normal_rms_0.02deg_radius_ge_500"][m]["met"] = (
            targets["normal_rms_0.02deg_radius_ge_500"][m]["worst_rms"] <= 0.02
        )
        targets["normal_rms_0.05deg_radius_200"][m]["met"] = (
            targets["normal_rms_0.05deg_radius_200"][m]["worst_rms"] <= 0.05
        )
    print(
        json.dumps(
            {
                "config": {
                    "tracker_noise": {"mm": TRACKER_MM, "deg": TRACKER_DEG},
                    "sensor_noise_um_calibration": cfg.laser.sim.noise_mm * 1000.0,
                    "mounting_error": {"mm": cfg.laser.sim.mounting_mm, "deg": cfg.laser.sim.mounting_deg},
                    "standoff_mm": cfg.laser.standoff_mm,
                    "trials": args.trials,
                    "normal_rigs": args.rigs,
                    "normal_samples_per_panel": args.samples * args.rigs * len(NOISE_UM),
                },
                "calibration": cal,
                "calibration_30_linearity_0.02pct_fso": {m: lin[m] for m in ("lsq", "paper6")},
                "normal": normal,
                "targets": targets,
                "runtime_s": {"calibration": round(t1 - t0, 2), "normal": round(t2 - t1, 2)},
            }
        )
    )


if __name__ == "__main__":
    main()
