"""Accuracy of the closed loop over many runs, in simulated time (`cellgate demo --sim-time`).

    python tools/bench/closed_loop.py [--trials N] [--seed S] [--jobs J]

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
import multiprocessing
import sys
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from contextlib import nullcontext

# Run as a script: its directory off sys.path (the spawned trial processes inherit that sys.path).
if __name__ == "__main__" and not __package__:
    import _isolate  # noqa: F401

import numpy as np

from cellgate.demo.plant import CalibrationError
from cellgate.demo.simtime import run_sim
from gateway.config import load_config


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=1, help="trials run side by side, one process each")
    ap.add_argument("--config", help="cell config (default: the embedded default cell)")
    args = ap.parse_args(argv)
    if args.trials < 1 or args.jobs < 1:
        ap.error("--trials and --jobs must be at least 1")
    rng = np.random.default_rng(args.seed)
    errors = [
        CalibrationError(
            float(rng.uniform(-0.5, 0.5)),
            float(rng.uniform(-0.3, 0.3)),
            tuple(rng.uniform(-5, 5, 3).tolist()),
        )
        for _ in range(args.trials)
    ]
    work = [(args.config, error, args.seed + k) for k, error in enumerate(errors)]
    trials, refused = [], Counter()
    # Each trial is deterministic for its error and seed, so side by side they give the same results
    # (spawned: a fork of a process with threads, as a test runner has, can deadlock).
    spawn = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(args.jobs, mp_context=spawn) if args.jobs > 1 else nullcontext() as pool:
        results = (pool.map if pool else map)(_trial, *zip(*work))
        for k, (trial, reasons) in enumerate(results):
            refused.update(reasons)
            trials.append(trial)
            print(
                f"trial {k + 1}/{args.trials}: {trial['final_position_error_mm']:.4f} mm "
                f"{trial['final_angle_error_deg']:.5f} deg, {trial['wall_s']:.1f} s",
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


def _trial(config: str | None, error: CalibrationError, seed: int) -> tuple[dict, dict]:
    """One trial: its figures and its refusals by reason."""
    run = run_sim(load_config(config), error, corrected=True, seed=seed, log=lambda _m: None)
    keys = ("final_position_error_mm", "final_angle_error_deg", "corrections", "final_alignment", "drilling")
    keys += ("limit_violations", "job", "fault", "wall_s", "simulated_s")
    error_of = {"yaw_deg": error.yaw_deg, "pitch_deg": error.pitch_deg, "offset_mm": list(error.offset_mm)}
    return {"error": error_of, **{k: run[k] for k in keys}}, run["refused_by_reason"]


def _normal_error(trial: dict) -> float:
    """The drilling step's tool-to-normal angle after `align`, inf where it did not run."""
    drilling = trial["drilling"]
    return drilling["normal_error_deg"] if drilling else float("inf")


if __name__ == "__main__":
    sys.exit(main())
