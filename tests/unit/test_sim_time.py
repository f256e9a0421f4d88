"""The whole cell in simulated time: the closed loop lands over two calibration errors (one round of
two processes: the benchmark's 50 trials are in docs/benchmarks.md), and a run is deterministic for
its seed.

These run the standard path end to end (about a minute each on a quiet machine): the same
daemon code, drives, plant, camera and vision service as `cellgate demo`, on the stepped clock.
"""

from __future__ import annotations

import json

import pytest

from cellgate.demo.plant import CalibrationError
from cellgate.demo.simtime import run_sim
from cellgate.demo.simvision import VisionWorker, VisionWorkerError
from gateway.config import load_config
from tools.bench import closed_loop

pytestmark = pytest.mark.slow


def test_the_closed_loop_lands_over_two_errors_and_a_run_repeats_exactly(capsys):
    assert closed_loop.main(["--trials", "2", "--seed", "7", "--jobs", "2"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["completed"] == 2 and out["limit_violations"] == 0
    assert out["final_position_error_mm"]["max"] <= 0.5, out["final_position_error_mm"]
    assert out["final_angle_error_deg"]["max"] <= 0.05, out["final_angle_error_deg"]
    assert out["drilling_normal_error_deg"]["max"] <= 0.05, out["drilling_normal_error_deg"]
    # the first trial again, with its error and seed: the same outcome to the last digit
    first = out["runs"][0]
    e = first["error"]
    error = CalibrationError(e["yaw_deg"], e["pitch_deg"], tuple(e["offset_mm"]))
    again = run_sim(load_config(), error, corrected=True, seed=7, log=lambda _m: None)
    for key in first.keys() - {"error", "wall_s"}:  # the drilling alignment and simulated_s too
        assert json.dumps(again[key], sort_keys=True) == json.dumps(first[key], sort_keys=True), key
    assert again["limit_violations"] == 0 and not again["paused"]


def test_the_final_alignment_at_rest_lands_what_the_path_did_not_correct():
    """No correction along the path (its thresholds out of reach): the final alignment alone,
    dwelling and moving at rest, brings the engine from millimetres to within final_mm."""
    cfg = load_config(overrides={"correction": {"threshold_mm": 1000.0, "threshold_deg": 100.0}})
    run = run_sim(cfg, CalibrationError(), corrected=True, seed=3, log=lambda _m: None)
    final = run["final_alignment"]
    assert run["corrections"] == 0 and run["job"] == "completed", run["fault"]
    assert final["state"] == "done" and 1 <= final["moves"] <= cfg.correction.final_max_moves, final
    assert run["final_position_error_mm"] <= 0.5 and run["final_angle_error_deg"] <= 0.05
    assert run["limit_violations"] == 0


def test_the_vision_worker_names_a_failed_frame_and_a_death():
    """A frame the worker cannot render comes back as a one-line error naming it; a dead worker
    is named as such, not a hang."""
    cfg = load_config()
    worker = VisionWorker(cfg, seed=1)
    try:
        worker.submit(0, [float("nan")] * 6, 1.0)
        with pytest.raises(VisionWorkerError, match=r"frame 0: ValueError: pose must be 6 finite numbers"):
            worker.next_pose()
        worker.proc.kill()
        worker.proc.wait()
        with pytest.raises(VisionWorkerError, match="the vision worker died"):
            worker.submit(1, [3000.0, 0, 0, 0, 0, 0], 2.0)
            worker.next_pose()
    finally:
        worker.close()
