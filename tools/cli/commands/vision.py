"""`cellgate vision`: the camera pose service, and `vision measure` / `vision render` as tools.

cellgate vision --config CFG [--source zenoh|DIR|camera:N]    the service (default: Zenoh frames)
cellgate vision measure --config CFG IMAGE [--json] [--stage ellipse|lowrank]
cellgate vision render --config CFG --pose X Y Z ROLL PITCH YAW --out IMAGE [--noise ...]
"""

from __future__ import annotations

import argparse

from ..common import CliError, add_config, add_json, config_of, emit, finite_float, inherit, table


def register(sub: argparse._SubParsersAction) -> None:
    vision = sub.add_parser(
        "vision",
        help="camera pose service; measure or render ring-target images",
        description="Without a subcommand: the camera pose service (publishes cell/<id>/vision/pose).",
    )
    add_config(vision)
    _add_service_options(vision)
    vsub = vision.add_subparsers(dest="vision_command", metavar="SUBCOMMAND")
    vision.set_defaults(func=run_serve)

    serve = vsub.add_parser("serve", help="the camera pose service (same as no subcommand)")
    add_config(serve)
    _add_service_options(serve)
    inherit(serve, "config", "source", "log_level")
    serve.set_defaults(func=run_serve)

    m = vsub.add_parser(
        "measure",
        help="target pose in frame B from an image file",
        description=(
            "Measure the ring target's pose (frame B) in an 8-bit image; roll is not measured (null)."
        ),
    )
    add_config(m)
    add_json(m)
    m.add_argument("image", metavar="IMAGE", help="image file (PNG, PGM, TIFF, ...), 8-bit")
    m.add_argument(
        "--stage",
        choices=("ellipse", "lowrank"),
        default="lowrank",
        help="last stage to run (default lowrank)",
    )
    m.set_defaults(func=run_measure)

    r = vsub.add_parser(
        "render",
        help="simulated camera image of the target at a pose in frame B",
        description="Render the target at X Y Z (mm), ROLL PITCH YAW (deg) in frame B, "
        "R = from_euler('xyz', [roll, pitch, yaw], degrees=True).",
    )
    add_config(r)
    r.add_argument(
        "--pose", nargs=6, type=finite_float, required=True, metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW")
    )
    r.add_argument("--out", required=True, metavar="IMAGE", help="output file (PNG recommended)")
    r.add_argument("--noise", type=finite_float, default=2.0, help="sensor noise sigma, grey levels (2)")
    r.add_argument("--blur", type=finite_float, default=1.0, help="Gaussian blur sigma, px (1)")
    r.add_argument("--gradient", type=finite_float, default=0.0, help="illumination gradient, relative (0)")
    r.add_argument("--occlusion", type=finite_float, default=0.0, help="occluded share of the plate, 0..1")
    r.add_argument("--clutter", type=int, default=0, help="number of background shapes (0)")
    r.add_argument("--seed", type=int, default=0, help="random seed (0)")
    r.set_defaults(func=run_render)


def _add_service_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--source",
        default="zenoh",
        help="frames from: 'zenoh' (cell/<id>/camera/image, default), a directory of images, or camera:N",
    )
    p.add_argument("--log-level", default="INFO", help="logging level (INFO)")


def run_measure(args: argparse.Namespace) -> int:
    from vision.measure import PoseMeter
    from vision.service import read_gray

    cfg = config_of(args)
    img = read_gray(args.image)
    result = PoseMeter.from_config(cfg).measure(img, refine_stage=args.stage == "lowrank")
    out = result.to_dict()

    def text(o: dict) -> str:
        if not o["valid"]:
            return f"no valid pose: {o['reason']}"
        p, rpy = o["position_mm"], o["rpy_deg"]
        rows = [
            ("x", "mm", f"{p[0]:.3f}"),
            ("y", "mm", f"{p[1]:.4f}"),
            ("z", "mm", f"{p[2]:.4f}"),
            ("roll", "deg", "not measured"),
            ("pitch", "deg", f"{rpy[1]:.4f}"),
            ("yaw", "deg", f"{rpy[2]:.4f}"),
        ]
        return table(rows, ("target (frame B)", "unit", "value")) + (
            f"\nstage {o['stage']}, residual {o['residual']:.4g}"
            + (f"; {o['reason']}" if o["reason"] else "")
        )

    emit(out, args.json, text)
    return 0


def run_render(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from vision.render import Effects, render_frame

    cfg = config_of(args)
    if not 0.0 <= args.occlusion <= 1.0:
        raise CliError(f"--occlusion must be within 0..1, got {args.occlusion}")
    if args.noise < 0 or args.blur < 0 or args.clutter < 0:
        raise CliError("--noise, --blur and --clutter must not be negative")
    fx = Effects(args.noise, args.blur, args.gradient, args.occlusion, args.clutter)
    img = render_frame(cfg, args.pose, np.random.default_rng(args.seed), fx)
    try:
        ok = cv2.imwrite(args.out, img)
    except cv2.error:
        ok = False
    if not ok:
        raise CliError(f"cannot write image {args.out!r} (unknown extension or unwritable path)")
    return 0


def run_serve(args: argparse.Namespace) -> int:
    import logging
    import signal
    import threading

    from vision.service import VisionService

    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg = config_of(args)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        VisionService(cfg).serve(stop, source=args.source)
    except KeyboardInterrupt:
        stop.set()
    return 0
