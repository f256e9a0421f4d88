"""The soak in CI: two minutes of the default job back to back at 2 ms, with vision poses arriving
(tools/bench/soak.py; the hour-long run is the benchmark's default)."""

from __future__ import annotations

import json

import pytest

from tools.bench import soak

pytestmark = pytest.mark.slow


def test_two_minutes_of_jobs_end_without_a_fault_or_a_leak_and_record_as_predicted(capsys):
    status = soak.main(["--seconds", "120"])
    text = capsys.readouterr().out
    print(text)  # the figures, shown by `pytest -rP`
    out = json.loads(text)
    assert status == 0, out["jobs"]
    assert out["jobs"]["run"] >= 2, "the second job starts where the first ended: an approach, then the path"
    assert out["jobs"]["by_outcome"] == {"completed": out["jobs"]["run"]}
    assert out["corrections"]["fused"] > 0 and out["corrections"]["applied"] > 0, out["corrections"]
    assert out["rss_mb"]["growth"] < 10.0, out["rss_mb"]
    assert 0.9 <= out["record"]["ratio"] <= 1.1, out["record"]
    assert out["record"]["lost_rows"] == 0
    budget = out["late_budget"]
    if budget is not None:  # cyclictest is installed: missed cycles within a generous share of its stalls
        assert budget["daemon_missed"] <= 3 * budget["allowed"], budget
