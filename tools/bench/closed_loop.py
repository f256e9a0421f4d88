"""Accuracy of the closed loop over many runs, in simulated time (`cellgate demo --sim-time`).

    python tools/bench/closed_loop.py [--trials N] [--seed S]

Each trial draws a nacelle calibration error (yaw within +-0.5 deg, pitch within +-0.3 deg, an
offset within +-5 mm on each axis of frame B), runs the standard path with online correction and
the final alignment, then the drilling step (`align` on the laser normals), and measures the final
error against the true nacelle and the tool's angle to the skin's true normal. Prints one JSON
object: every trial's error and outcome, p50/p95/max of the final position and angle errors and of
the drilling normal error, corrections applied and refusals by reason, limit violations, wall time
per trial.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter

if not __package__:  # run as a script: this directory off sys.path before the packages load
    import _isolate  # noqa: F401

import numpy as np

from cellgate.demo.plant import CalibrationError
from cellgate.demo.simtime import run_sim
from gateway.config import load_config


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--config", help="cell config (default: the embedded default cell)")
    args = ap.parse_args(argv)
    if args.trials < 1:
        ap.error("--trials must be at least 1")
    cfg = load_config(args.config)
    rng = np.random.default_rng(args.seed)
    trials, refused = [], Counter()
    for k in range(args.trials):
        error = CalibrationError(
            float(rng.uniform(-0.5, 0.5)),
            float(rng.uniform(-0.3, 0.3)),
            tuple(rng.uniform(-5, 5, 3).tolist()),
        )
        run = run_sim(cfg, error, corrected=True, seed=args.seed + k, log=lambda _m: None)
        refused.update(run["refused_by_reason"])
        trials.append(
            {
                "error": {
                    "yaw_deg": error.yaw_deg,
                    "pitch_deg": error.pitch_deg,
                    "offset_mm": list(error.offset_mm),
                },
                "final_position_error_mm": run["final_position_error_mm"],
                "final_angle_error_deg": run["final_angle_error_deg"],
                "corrections": run["corrections"],
                "final_alignment": run["final_alignment"],
                "drilling": run["drilling"],
                "limit_violations": run["limit_violations"],
                "job": run["job"],
                "fault": run["fault"],
                "wall_s": run["wall_s"],
                "simulated_s": run["simulated_s"],
            }
        )
        print(
            f"trial {k + 1}/{args.trials}: {run['final_position_error_mm']:.4f} mm "
            f"{run['final_angle_error_deg']:.5f} deg, {run['wall_s']:.1f} s",
            file=sys.stderr,
        )
    mm = np.array([t["final_position_error_mm"] for t in trials])
    deg = np.array([t["final_angle_error_deg"] for t in trials])

    def stats(a: np.ndarray) -> dict:
        return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)), "max": float(a.max())}

    out = {
        "bench": "closed_loop",
        "trials": args.trials,
        "seed": args.seed,
        "final_position_error_mm": stats(mm),
        "final_angle_error_deg": stats(deg),
        "drilling_normal_error_deg": stats(np.array([_normal_error(t) for t in trials])),
        "corrections_applied": int(sum(t["corrections"] for t in trials)),
        "refused_by_reason": dict(refused),
        "limit_violations": int(sum(t["limit_violations"] for t in trials)),
        "completed": sum(t["job"] == "completed" for t in trials),
        "wall_s_per_trial": stats(np.array([t["wall_s"] for t in trials])),
        "runs": trials,
    }
    print(json.dumps(out))
    return 0 if out["completed"] == args.trials else 1


def _normal_error(trial: dict) -> float:
    """The drilling step's tool-to-normal angle after `align`, inf where it did not run."""
    drilling = trial["drilling"]
    return drilling["normal_error_deg"] if drilling else float("inf")


if __name__ == "__main__":
    sys.exit(main())
