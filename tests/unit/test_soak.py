"""The soak's short version in CI: jobs of a fifth of the standard path back to back at 2 ms for 30 s
(the job running at its end is let finish), with vision poses arriving at 10 Hz, the drives in their own
process as the demo runs them (tools/bench/soak.py; the hour-long run is the benchmark's default).

It checks what must hold on any machine: jobs run end to end without a fault, the poses are all
accounted for (fused, or refused and counted), they steer, no record row is lost and the record
costs what docs/benchmarks.md predicts. Memory growth and missed cycles against cyclictest are the
hour's acceptance figures: this run prints them (`pytest -rP`), but a minute on a shared CI
machine cannot judge them. For the same reason its supervision windows are the fault tests' wide
ones (test_fault_injection.daemon_config): on a loaded 2-core machine the drives' process stalls
for 100 ms and more, and a minute faulted on lost feedback and on the drives' SYNC watchdog.
"""

from __future__ import annotations

import json

from tests.unit.test_fault_injection import daemon_config
from tools.bench import soak


def test_jobs_back_to_back_complete_fuse_every_pose_and_record_as_predicted(tmp_path, capfd):
    cfg = daemon_config(tmp_path, path_rows=60)  # jobs of a fifth of the standard path: two or three
    rc = soak.main(["--seconds", "30", "--idle", "3", "--cyclictest-s", "5", "--config", str(cfg)])
    text = capfd.readouterr().out  # the benchmark re-executes itself in a network namespace
    print(text)
    out = json.loads(text.strip().splitlines()[-1])
    assert rc == 0 and out["error"] is None, (out["jobs"], out["error"])
    assert out["idle"] == {"seconds": 3.0, "fault": None}
    assert out["jobs"]["by_outcome"] == {"completed": out["jobs"]["run"]}, out["jobs"]
    assert all(run["final_alignment"] == "done" for run in out["jobs"]["runs"]), out["jobs"]
    c = out["corrections"]
    # `skipped` counts poses that came with no job and corrections the loop had moved past: at most
    # that many poses, and a few on their way at the end, are not fused or refused
    taken = sum(c[k] for k in ("fused", "rejected", "invalid", "replayed"))
    published = c["poses_published"]
    assert published - 5 - c["skipped"] <= taken <= published, c
    assert c["invalid"] == c["replayed"] == 0 and c["applied"] > 0, c
    assert out["record"]["lost_rows"] == 0
    assert 0.9 <= out["record"]["ratio"] <= 1.05, out["record"]
