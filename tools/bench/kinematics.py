"""Benchmark of the platform inverse kinematics; prints one JSON object.

    python tools/bench/kinematics.py [--config CFG] [--poses N] [--repeats R]

vectorized: poses/s of PosePlatform.inverse on an (N, 5) array (limits checked), median of R runs.
single: latency of one pose (shape (5,)), median and p99 over many calls, in microseconds.
Poses are drawn uniformly over the joint box (every axis anywhere within its limits).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from gateway.config import AXIS_NAMES, load_config
from gateway.kinematics import PosePlatform


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--poses", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--single-calls", type=int, default=20_000)
    args = ap.parse_args()

    cfg = load_config(args.config)
    platform = PosePlatform.from_config(cfg)
    rng = np.random.default_rng(1)
    low = np.array([cfg.axes[n].min for n in AXIS_NAMES])
    high = np.array([cfg.axes[n].max for n in AXIS_NAMES])
    poses = platform.forward(rng.uniform(low, high, size=(args.poses, 5)))

    rates = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        platform.inverse(poses)
        rates.append(args.poses / (time.perf_counter() - t0))

    one = poses[0]
    for _ in range(1000):  # warm up
        platform.inverse(one)
    lat = np.empty(args.single_calls)
    for i in range(args.single_calls):
        t0 = time.perf_counter_ns()
        platform.inverse(poses[i % args.poses])
        lat[i] = (time.perf_counter_ns() - t0) / 1000.0

    rate = {"median": round(statistics.median(rates)), "min": round(min(rates)), "max": round(max(rates))}
    single = {"median": round(float(np.median(lat)), 2), "p99": round(float(np.percentile(lat, 99)), 2)}
    print(json.dumps({
        "vectorized_poses_per_s": {**rate, "batch": args.poses, "repeats": args.repeats},
        "single_pose_us": {**single, "calls": args.single_calls},
        "targets": {"vectorized_poses_per_s": 1_000_000, "single_pose_us": 20},
    }))  # fmt: skip


if __name__ == "__main__":
    main()
