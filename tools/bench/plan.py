"""Benchmark of the offline trajectory and the replan after a correction; prints one JSON object.

    python tools/bench/plan.py [--config CFG] [--repeats R]

plan_s: wall time of plan_path on the standard path at the configured cycle (median of R runs).
replan_ms: wall time of replan from 10%, 50% and 90% of the way, with the correction the closed-loop case's
  closed-loop figure implies (0.3 deg yaw, 0.2 deg pitch about the current target, 3 mm), median and
  max of R runs each; blend_s is how long that correction takes to blend in within the limits.
duration_s and its ratio to the lower bound (gateway.trajectory.duration_lower_bound: the larger of
  the velocity-only time along the path and each axis's own time-optimal jerk-limited rest-to-rest
  move, both at the full configured limits).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from scipy.spatial.transform import Rotation

from gateway.config import load_config
from gateway.trajectory import duration_lower_bound, plan_path, replan
from gateway.trajectory.path import homogeneous


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    cfg = load_config(args.config)

    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        plan = plan_path(cfg)
        times.append(time.perf_counter() - t0)
    bound = duration_lower_bound(cfg)

    rotation = Rotation.from_euler("zy", [0.3, 0.2], degrees=True)
    replans = {}
    for share in (0.1, 0.5, 0.9):
        k = int(share * (len(plan) - 1))
        centre = plan.pose[k, :3].copy()  # plan arrays are read-only; scipy wants writable buffers
        T = homogeneous(rotation, centre - rotation.apply(centre) + [0.0, 3.0, 0.0])
        replan(plan, k, T)  # warm up
        lat = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            new = replan(plan, k, T)
            lat.append((time.perf_counter() - t0) * 1000.0)
        replans[f"{round(share * 100)}%"] = {
            "median": round(statistics.median(lat), 2),
            "max": round(max(lat), 2),
            "remaining_samples": len(plan) - k,
            "blend_s": round(new.settled_index * new.dt, 3),
        }

    print(json.dumps({
        "cycle_ms": cfg.cycle_ms,
        "samples": len(plan),
        "plan_s": {"median": round(statistics.median(times), 3), "max": round(max(times), 3)},
        "replan_ms": replans,
        "duration_s": round(plan.duration, 3),
        "lower_bound_s": round(bound["lower_bound_s"], 3),
        "lower_bound_parts_s": {k: round(v, 3) for k, v in bound.items() if k != "lower_bound_s"},
        "duration_ratio": round(plan.duration / bound["lower_bound_s"], 4),
        "corridor_mm": round(plan.corridor_mm, 5),
        "limit_fractions": [cfg.trajectory.velocity_fraction, cfg.trajectory.acceleration_fraction,
                            cfg.trajectory.jerk_fraction],
        "targets": {"plan_s": 2.0, "replan_ms": 20.0, "duration_ratio": 1.2},
        "repeats": args.repeats,
    }))  # fmt: skip


if __name__ == "__main__":
    main()
