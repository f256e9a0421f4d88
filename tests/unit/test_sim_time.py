"""The whole cell in simulated time: deterministic for a seed, and the closed loop lands.

These run the standard path end to end (about half a minute each on a quiet machine): the same
daemon code, drives, plant, camera and vision service as `cellgate demo`, on the stepped clock.
"""

from __future__ import annotations

import json

import pytest

from cellgate.demo.plant import CalibrationError
from cellgate.demo.simtime import run_sim
from gateway.config import load_config
from tools.bench import closed_loop

pytestmark = pytest.mark.slow
WALL_FIELDS = ("wall_s",)


def _quiet(_msg: str) -> None:
    pass


def test_a_simulated_run_is_deterministic_for_its_seed():
    cfg = load_config()
    runs = [run_sim(cfg, CalibrationError(), corrected=True, seed=1, log=_quiet) for _ in range(2)]
    for run in runs:
        for key in WALL_FIELDS:
            run.pop(key)
    assert json.dumps(runs[0], sort_keys=True) == json.dumps(runs[1], sort_keys=True)
    run = runs[0]
    assert run["job"] == "completed" and run["fault"] is None
    assert run["final_position_error_mm"] <= 0.5 and run["final_angle_error_deg"] <= 0.05
    assert run["limit_violations"] == 0 and not run["paused"]


def test_the_closed_loop_lands_over_five_calibration_errors(capsys):
    assert closed_loop.main(["--trials", "5", "--seed", "7"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["completed"] == 5 and out["limit_violations"] == 0
    assert out["final_position_error_mm"]["max"] <= 0.5, out["final_position_error_mm"]
    assert out["final_angle_error_deg"]["max"] <= 0.05, out["final_angle_error_deg"]
