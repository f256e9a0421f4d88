"""The soak's short version in CI: a minute of the default job back to back at 2 ms, with vision
poses arriving (tools/bench/soak.py; the hour-long run is the benchmark's default).

It checks what must hold on any machine: jobs run end to end, the poses are fused and steer, no
record row is lost and the record costs what docs/benchmarks.md predicts (less the missed cycles'
rows). Memory growth and missed cycles against cyclictest are the hour's acceptance figures: this
minute prints them (`pytest -rP`) but a minute on a shared CI machine cannot judge them.
"""

from __future__ import annotations

import json

import pytest

from tools.bench import soak

pytestmark = pytest.mark.slow


def test_a_minute_of_jobs_runs_fuses_poses_and_records_as_predicted(capsys):
    soak.main(["--seconds", "60"])
    text = capsys.readouterr().out
    print(text)
    out = json.loads(text)
    assert out["jobs"]["by_outcome"].get("completed", 0) >= 1, out["jobs"]
    assert out["corrections"]["fused"] > 0 and out["corrections"]["applied"] > 0, out["corrections"]
    assert out["record"]["lost_rows"] == 0
    assert 0.8 <= out["record"]["ratio"] <= 1.02, out["record"]
    assert out["rss_mb"]["end"] > 0 and out["cycles"]["count"] > 0
