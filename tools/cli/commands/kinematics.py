"""`cellgate ik` and `cellgate fk`: the pose platform's kinematics as a calculator."""

from __future__ import annotations

import argparse

import numpy as np

from gateway.config import AXIS_NAMES, AXIS_UNITS

from ..common import add_config, add_json, config_of, emit, finite_float, integer, table


def register(sub: argparse._SubParsersAction) -> None:
    ik = sub.add_parser(
        "ik",
        help="axis values and counts for a target pose in frame A",
        description="Inverse kinematics: target centre X Y Z (mm, frame A), PITCH, YAW (deg).",
    )
    add_config(ik)
    add_json(ik)
    for name, unit in zip(("X", "Y", "Z", "PITCH", "YAW"), ("mm", "mm", "mm", "deg", "deg")):
        ik.add_argument(name.lower(), metavar=name, type=finite_float, help=f"{name} ({unit})")
    ik.set_defaults(func=run_ik)

    fk = sub.add_parser(
        "fk",
        help="target pose in frame A for axis encoder counts",
        description="Forward kinematics from the five axes' encoder counts.",
    )
    add_config(fk)
    add_json(fk)
    fk.add_argument(
        "--counts", nargs=5, type=integer, required=True, metavar=AXIS_NAMES, help="counts X Y B1 B2 C"
    )
    fk.set_defaults(func=run_fk)


def run_ik(args: argparse.Namespace) -> int:
    from gateway.kinematics import PosePlatform  # scipy: not at the parser's build (see plan.py)

    platform = PosePlatform.from_config(config_of(args))
    pose = np.array([args.x, args.y, args.z, args.pitch, args.yaw])
    q = platform.inverse(pose)
    counts = platform.joints.to_counts(q)
    out = {
        "axes": {n: float(v) for n, v in zip(AXIS_NAMES, q)},
        "counts": {n: int(c) for n, c in zip(AXIS_NAMES, counts)},
        "condition": float(platform.condition(pose)),
    }
    emit(
        out,
        args.json,
        lambda o: (
            table(
                [(n, AXIS_UNITS[n], f"{o['axes'][n]:.4f}", o["counts"][n]) for n in AXIS_NAMES],
                ("axis", "unit", "value", "counts"),
            )
            + f"\nJacobian condition number: {o['condition']:.1f}"
        ),
    )
    return 0


def run_fk(args: argparse.Namespace) -> int:
    from gateway.kinematics import PosePlatform  # scipy: not at the parser's build (see plan.py)

    platform = PosePlatform.from_config(config_of(args))
    q = platform.joints.from_counts(np.array(args.counts, dtype=np.int64))
    platform.joints.check(q)
    pose = platform.forward(q)
    out = {
        "position_mm": [float(v) for v in pose[:3]],
        "pitch_deg": float(pose[3]),
        "yaw_deg": float(pose[4]),
        "axes": {n: float(v) for n, v in zip(AXIS_NAMES, q)},
    }
    emit(
        out,
        args.json,
        lambda o: table(
            [
                ("x", "mm", f"{pose[0]:.4f}"),
                ("y", "mm", f"{pose[1]:.4f}"),
                ("z", "mm", f"{pose[2]:.4f}"),
                ("pitch", "deg", f"{pose[3]:.6f}"),
                ("yaw", "deg", f"{pose[4]:.6f}"),
            ],
            ("target", "unit", "value"),
        ),
    )
    return 0
