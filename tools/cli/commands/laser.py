"""`cellgate laser`: the laser normal service and its tools (calibrate, normal, simulate, plan).

`cellgate laser --config CFG` (or `cellgate laser serve`) runs the service.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from pathlib import Path

import numpy as np

from ..common import CliError, add_config, add_json, config_of, emit, finite_float, inherit, table

SURFACES = ("plate", "sphere", "cylinder")


def register(sub: argparse._SubParsersAction) -> None:
    laser = sub.add_parser(
        "laser",
        help="laser normal service and tools (calibrate, normal, simulate, plan)",
        description="Without a subcommand: run the laser normal service (raw readings in, normals out).",
    )
    _service_options(laser)
    laser.set_defaults(func=run_service)
    tools = laser.add_subparsers(dest="laser_command", metavar="SUBCOMMAND")

    serve = tools.add_parser("serve", help="run the laser normal service (same as the bare form)")
    _service_options(serve)
    inherit(serve, "config", "calibration", "method", "simulate", "duration")
    serve.set_defaults(func=run_service)

    cal = tools.add_parser(
        "calibrate",
        help="calibrate the sensors from plate poses (CSV a,b,c,d,l1,l2,l3,l4)",
        description="Least squares over all poses with |u|=1 (lsq), or the paper's six-pose method (paper6).",
    )
    add_config(cal)
    add_json(cal)
    cal.add_argument("--planes", required=True, metavar="FILE.csv", help="plate planes and readings")
    cal.add_argument("--out", required=True, metavar="CAL.json", help="calibration file to write")
    cal.add_argument("--method", choices=("lsq", "paper6"), default="lsq")
    cal.set_defaults(func=run_calibrate)

    nrm = tools.add_parser(
        "normal",
        help="surface normal from four readings",
        description="Normal in the tool frame (toward the tool, n_z < 0). Exit 0 valid, 1 refused.",
    )
    nrm.add_argument("--calibration", required=True, metavar="CAL.json")
    add_config(nrm)
    add_json(nrm)
    nrm.add_argument("--method", choices=("plane", "mls", "quadric", "radius"), default=None)
    for i in range(1, 5):
        nrm.add_argument(f"l{i}", metavar=f"L{i}", type=finite_float, help=f"reading of sensor {i} (mm)")
    nrm.set_defaults(func=run_normal)

    sim = tools.add_parser(
        "simulate",
        help="simulated plate-pose CSV, or readings on a chosen surface (optionally published)",
        description="Simulated sensors: the nominal layout with the config's mounting errors (laser.sim).",
    )
    add_config(sim)
    add_json(sim)
    sim.add_argument("--seed", type=int, default=None, help="random seed (default laser.sim.seed)")
    sim.add_argument("--planes", metavar="OUT.csv", help="write a calibration data set (planned poses)")
    sim.add_argument("--poses", type=int, default=30, help="plate poses for --planes")
    sim.add_argument("--tracker-um", type=finite_float, default=5.0, help="tracker plane distance noise")
    sim.add_argument("--tracker-deg", type=finite_float, default=0.005, help="tracker plane normal noise")
    sim.add_argument("--truth", metavar="TRUTH.json", help="write the simulated sensors as a CAL.json")
    sim.add_argument("--surface", choices=SURFACES, default="plate", help="surface for readings")
    sim.add_argument("--radius", type=finite_float, default=500.0, help="sphere/cylinder radius, mm")
    sim.add_argument("--tilt-deg", type=finite_float, default=0.0)
    sim.add_argument("--azimuth-deg", type=finite_float, default=0.0)
    sim.add_argument("--standoff-mm", type=finite_float, default=None, help="default laser.standoff_mm")
    sim.add_argument(
        "--head-mm", type=finite_float, default=None, help="fastener head of this height under L1"
    )
    sim.add_argument("--publish", action="store_true", help="publish LaserRaw on cell/<id>/laser/raw")
    sim.add_argument("--rate", type=finite_float, default=50.0, help="publish rate, Hz")
    sim.add_argument("--count", type=int, default=0, help="messages to publish (0: until interrupted)")
    sim.set_defaults(func=run_simulate)

    plan = tools.add_parser(
        "plan", help="plate poses to measure for a well-conditioned calibration (for the technician)"
    )
    add_config(plan)
    add_json(plan)
    plan.add_argument("--poses", type=int, default=30)
    plan.add_argument("--tilt-max-deg", type=finite_float, default=20.0)
    plan.add_argument("--noise-um", type=finite_float, default=5.0, help="tracker noise for the prediction")
    plan.set_defaults(func=run_plan)


def _service_options(p: argparse.ArgumentParser) -> None:
    add_config(p)
    p.add_argument("--calibration", metavar="CAL.json", help="default: laser.calibration of the config")
    p.add_argument("--method", choices=("plane", "mls", "quadric", "radius"), default=None)
    p.add_argument(
        "--simulate",
        action="store_true",
        help="read simulated sensors (a plate at the working stand-off) instead of subscribing to laser/raw",
    )
    p.add_argument("--duration", type=finite_float, default=0.0, help="stop after this many s (0: never)")


# -- handlers -------------------------------------------------------------------------------------
def run_calibrate(args: argparse.Namespace) -> int:
    from vision.laser.calibration import calibrate
    from vision.laser.planes import read_planes_csv
    from vision.laser.sensors import SensorArray

    cfg = config_of(args)
    data = read_planes_csv(args.planes)
    nominal = SensorArray.nominal(cfg.laser)
    working = _readings_at(nominal, cfg.laser.standoff_mm)
    cal = calibrate(data, tuple(cfg.laser.range_mm), args.method, cfg.laser.calibration_limits, working)
    obj = cal.to_json()
    Path(args.out).write_text(json.dumps(obj, indent=2, allow_nan=False) + "\n", encoding="utf-8")

    def um(v):
        return "-" if v is None else f"{v * 1000:.2f}"

    rows = [
        (
            i + 1,
            " ".join(f"{v:9.4f}" for v in s["origin_mm"]),
            " ".join(f"{v:8.5f}" for v in s["direction"]),
            um(s["rms_mm"]),
            um(s["spot_sigma_mm"]),
            "-" if s["direction_sigma_deg"] is None else f"{s['direction_sigma_deg']:.4f}",
        )
        for i, s in enumerate(obj["sensors"])
    ]
    emit(
        obj,
        args.json,
        lambda o: (
            table(rows, ("sensor", "origin mm", "direction", "rms um", "spot sigma um", "dir sigma deg"))
            + f"\n{o['method']}: {o['poses']} poses, rms {o['rms_mm'] * 1000:.2f} um,"
            f" condition {o['condition']:.1f}" + f"\nwritten to {args.out}"
        ),
    )
    return 0


def run_normal(args: argparse.Namespace) -> int:
    from gateway.config.laser import NormalValidityConfig
    from vision.laser.calibration import load_calibration
    from vision.laser.normal import NormalEstimator

    sensors = load_calibration(args.calibration)
    readings = np.array([args.l1, args.l2, args.l3, args.l4])
    near, far = sensors.range_mm
    for i, v in enumerate(readings):
        if not near <= v <= far:
            raise CliError(f"L{i + 1} = {v:g} mm is outside the measuring range {near:g}-{far:g} mm")
    if args.config is not None:
        est = NormalEstimator.from_config(config_of(args).laser, sensors, args.method)
    else:
        est = NormalEstimator(sensors, args.method or "plane", validity=NormalValidityConfig())
    result = est.estimate(readings)
    if result.normal is None:
        raise CliError(result.reason)
    emit(
        result.to_json(),
        args.json,
        lambda o: (
            f"normal  {o['normal'][0]:+.6f} {o['normal'][1]:+.6f} {o['normal'][2]:+.6f}  (tool frame)\n"
            f"tilt    {o['tilt_deg']:.4f} deg\nresidual {o['residual_mm'] * 1000:.2f} um (plane)\n"
            f"valid   {o['valid']} ({o['reason']}, method {o['method']})"
        ),
    )
    return 0 if result.valid else 1


def run_simulate(args: argparse.Namespace) -> int:
    from vision.laser.sensors import SimulatedSensors

    cfg = config_of(args)
    sim = SimulatedSensors.from_config(cfg.laser, args.seed)
    if args.truth:
        truth = {
            "sensors": [
                {"origin_mm": [float(v) for v in o], "direction": [float(v) for v in u]}
                for o, u in zip(sim.truth.origins, sim.truth.directions)
            ],
            "rms_mm": 0.0,
            "condition": 0.0,
            "method": "truth",
            "range_mm": [float(v) for v in sim.truth.range_mm],
        }
        Path(args.truth).write_text(json.dumps(truth, indent=2) + "\n", encoding="utf-8")
    if args.planes:
        return _simulate_planes(args, cfg, sim)
    surface = _surface(args, cfg)
    if args.publish:
        return _publish(args, cfg, sim, surface)
    readings = sim.read(surface)
    obj = {
        "surface": args.surface,
        "readings_mm": [float(v) if np.isfinite(v) else None for v in readings],
        "true_normal": [float(v) for v in surface.normal_at(surface.drill_point())],
    }
    emit(obj, args.json, lambda o: " ".join("none" if v is None else f"{v:.6f}" for v in o["readings_mm"]))
    return 0


def run_plan(args: argparse.Namespace) -> int:
    from vision.laser.planner import plan_poses
    from vision.laser.sensors import SensorArray

    cfg = config_of(args)
    plan = plan_poses(
        SensorArray.nominal(cfg.laser),
        args.poses,
        args.tilt_max_deg,
        args.noise_um / 1000.0,
        cfg.laser.standoff_mm,
    )
    obj = {
        "poses": [
            {
                "tilt_deg": p.tilt_deg,
                "azimuth_deg": p.azimuth_deg,
                "standoff_mm": p.standoff_mm,
                "readings_mm": list(p.readings_mm),
            }
            for p in plan.poses
        ],
        "condition": plan.condition,
        "spot_sigma_um": plan.spot_sigma_mm * 1000.0,
        "direction_sigma_deg": plan.direction_sigma_deg,
    }
    rows = [
        (
            k + 1,
            f"{p.tilt_deg:.1f}",
            f"{p.azimuth_deg:.0f}",
            f"{p.standoff_mm:.1f}",
            " ".join(f"{v:.1f}" for v in p.readings_mm),
        )
        for k, p in enumerate(plan.poses)
    ]
    emit(
        obj,
        args.json,
        lambda o: (
            "Tilt the plate by `tilt`, its side toward `azimuth` (deg from +X_tool about +Z_tool) nearer the"
            " tool, and set it at `stand-off` on the tool axis; expect readings near these.\n"
            + table(rows, ("pose", "tilt deg", "azimuth deg", "stand-off mm", "expected L1..L4 mm"))
            + f"\npredicted at {args.noise_um:g} um tracker noise: spot sigma {o['spot_sigma_um']:.1f} um,"
            f" direction sigma {o['direction_sigma_deg']:.3f} deg, condition {o['condition']:.1f}"
        ),
    )
    return 0


def run_service(args: argparse.Namespace) -> int:
    from vision.laser.calibration import load_calibration
    from vision.laser.normal import NormalEstimator
    from vision.laser.sensors import SimulatedSensors
    from vision.laser.service import LaserService, SimulatedSource
    from vision.laser.surfaces import Surface, facing_pose

    cfg = config_of(args)
    path = args.calibration or (cfg.resolve(cfg.laser.calibration) if cfg.laser.calibration else None)
    if path is None:
        raise CliError("no calibration: pass --calibration CAL.json or set laser.calibration in the config")
    service = LaserService(cfg, NormalEstimator.from_config(cfg.laser, load_calibration(path), args.method))
    source = None
    if args.simulate:
        rot, t = facing_pose(cfg.laser.standoff_mm)
        source = SimulatedSource(
            SimulatedSensors.from_config(cfg.laser), Surface.plate(rotation=rot, translation=t)
        )
    stop = threading.Event()
    if args.duration > 0:
        threading.Timer(args.duration, stop.set).start()
    print(f"laser service: cell {cfg.cell_id}, method {service.estimator.method}", file=sys.stderr)
    try:
        service.serve(stop, source)
    except KeyboardInterrupt:
        stop.set()
    print(f"laser service: {service.seq} normals, {service.rejected} raw messages rejected", file=sys.stderr)
    return 0


# -- helpers -------------------------------------------------------------------------------------
def _readings_at(sensors, standoff_mm: float) -> np.ndarray:
    from vision.laser.surfaces import Surface, facing_pose

    rot, t = facing_pose(standoff_mm)
    return Surface.plate(rotation=rot, translation=t).intersect(sensors.origins, sensors.directions)


def _surface(args, cfg):
    from vision.laser.surfaces import Feature, Surface, facing_pose

    standoff = cfg.laser.standoff_mm if args.standoff_mm is None else args.standoff_mm
    rot, t = facing_pose(standoff, args.tilt_deg, args.azimuth_deg)
    pose = {"rotation": rot, "translation": t}
    surface = (
        Surface.plate(**pose)
        if args.surface == "plate"
        else getattr(Surface, args.surface)(args.radius, **pose)
    )
    if args.head_mm is not None:
        from vision.laser.sensors import SensorArray

        nominal = SensorArray.nominal(cfg.laser)
        l1 = surface.intersect(nominal.origins[0], nominal.directions[0])
        centre = surface.to_local(nominal.spots(np.array([l1, 0, 0, 0]))[0])
        surface = surface.with_features(Feature(tuple(centre), 3.0, "head", args.head_mm))
    return surface


def _simulate_planes(args, cfg, sim) -> int:
    from vision.laser.planes import planes_csv
    from vision.laser.planner import plan_poses
    from vision.laser.sensors import SensorArray
    from vision.laser.sim import simulate_planes

    plan = plan_poses(SensorArray.nominal(cfg.laser), args.poses, working_standoff_mm=cfg.laser.standoff_mm)
    rng = np.random.default_rng(cfg.laser.sim.seed if args.seed is None else args.seed)
    data = simulate_planes(sim, plan.poses, args.tracker_um / 1000.0, args.tracker_deg, rng)
    Path(args.planes).write_text(planes_csv(data), encoding="utf-8")
    emit(
        {"planes": args.planes, "poses": data.poses},
        args.json,
        lambda o: f"{o['poses']} plate poses written to {o['planes']}",
    )
    return 0


def _publish(args, cfg, sim, surface) -> int:
    import time

    from gateway.messaging import KeySpace, encode, open_session
    from vision.laser.service import raw_message

    if args.rate <= 0:
        raise CliError("--rate must be positive")
    key = KeySpace(cfg.cell_id).laser_raw
    sent = 0
    with open_session(cfg) as session:
        pub = session.declare_publisher(key)
        try:
            while args.count <= 0 or sent < args.count:
                pub.put(encode(raw_message(sim.read(surface), time.time(), sent)))
                sent += 1
                time.sleep(1.0 / args.rate)
        except KeyboardInterrupt:
            pass
    print(f"published {sent} LaserRaw messages on {key}", file=sys.stderr)
    return 0
