"""Soak of the gateway daemon: jobs back to back at 2 ms for an hour, with vision poses arriving.

    python tools/bench/soak.py [--seconds N] [--jobs J] [--idle S] [--busy] [--pose-hz H]
        [--sigma-mm S] [--sigma-deg D] [--cyclictest-s S] [--rss-every S] [--drives daemon|process]
        [--seed S] [--config CFG] [--keep DIR]

The daemon (`cellgate run`) runs as a process of its own, with a config made as the demo makes it
(cellgate.demo.cell.demo_config: a free loopback port, the run record in a temporary directory) at
a 2 ms cycle, and the simulated drives in a `cellgate drives` process of their own on udp_multicast,
as the demo runs them (the benchmark re-executes itself in a loopback-only network namespace,
cellgate.netns). `--drives daemon` puts them inside the daemon (`--sim-drives`, the virtual bus):
they then share its interpreter (on this 2-core machine, commit 235786a, both jobs of a minute
faulted that way: the drives answered late, and the following error grew past its window). This process
starts the default job again as soon as the last one has ended and its final alignment at rest is
done, for N seconds (default 3600; the job running at the end is let finish) or J jobs, while a synthetic
camera (cellgate.demo.pose_feed.PoseFeed) publishes vision poses on cell/<id>/vision/pose at H Hz:
the true target pose (off by the demo's calibration error) at the axes' actual positions of the
newest status, plus Gaussian noise of the stated sigma, stamped with the status's actual_stamp. No
image is rendered: the soak measures the gateway, not the renderer. A fault is
reset and the soak goes on. `--idle S`: the cell first rests S s after `ready` (a fault then is
`idle.fault`); `--busy`: a process of this user spins one core for the whole run (issue 11: idle
10 minutes, then 3 jobs, one core busy: `--idle 600 --jobs 3 --busy`).

Prints one JSON object:

    {"jobs": {"run", "by_outcome", "runs": [...]}, "cycles": {...}, "rss_mb": {...},
     "record": {...}, "corrections": {...}, "cyclictest": {"before", "after"}, "late_budget": {...}}

cycles: the daemon's counters (status `cycle`: count, late, missed, overruns, held). record_cycles:
the run record's rows, its cycle slots on the loop's clock, missed (slots without a row), jitter
p99. rss_mb: the daemon's VmRSS sampled every S s; `start` after the first job, `end`, `growth`,
and `slope_per_h` (a straight line fitted from the first job's end on). record: bytes on disk
against the prediction (docs/benchmarks.md, "Soak": one CYCLE_DTYPE row per cycle slot, plus
POSE_EVENT_BYTES per fused pose). cyclictest (tools/bench/rt_loop.py's helper) runs at the same
period and priority for a short window right before and right after; late_budget sets the daemon's
missed and late cycles against cyclictest's late wake-ups, scaled to the soak's length.
Exit status 1 if a job faulted or the daemon died.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

if not __package__:  # run as a script: this directory off sys.path, the repository's root on it
    import _isolate  # noqa: F401

    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np

from cellgate import netns
from cellgate.demo import error_args, error_of
from cellgate.demo.cell import _spawn, _stop, _wait_job, _wait_ready, demo_config
from cellgate.demo.plant import CellPlant
from cellgate.demo.pose_feed import PoseFeed
from gateway.canbus import foreign_interfaces
from gateway.config import load_config
from gateway.daemon.client import DaemonClient, DaemonError
from gateway.record import CYCLE_DTYPE, latest_record, read_record
from tools.bench.rt_loop import cyclictest

CYCLE_MS = 2.0
POSE_EVENT_BYTES = 700
"""events.jsonl bytes per fused vision pose: its `vision_pose` and `estimate` lines (690 B measured);
the record's other events (state changes, commands, corrections) are a few dozen per job."""
FINAL_ALIGN_S = 120.0
"""A job's time limit beyond its planned duration: the final alignment's dwell and moves."""


class RssSampler:
    """The daemon's resident set (VmRSS, /proc/PID/status) every `every` s, and at each job's end."""

    def __init__(self, pid: int, every: float):
        self.path = Path(f"/proc/{pid}/status")
        self.t0 = time.monotonic()
        self.samples: list[tuple[float, float]] = []
        self.job_ends: list[tuple[float, float]] = []
        """At rest after each job and its final alignment: the same point of every job, so what
        one job's plans and estimate hold in between does not count as growth."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(every,), name="rss", daemon=True)
        self._thread.start()

    def sample(self) -> tuple[float, float] | None:
        try:
            lines = self.path.read_text().splitlines()
        except OSError:  # the daemon has gone
            return None
        kb = next(int(line.split()[1]) for line in lines if line.startswith("VmRSS:"))
        self.samples.append((time.monotonic() - self.t0, kb / 1024))
        return self.samples[-1]

    def job_end(self) -> None:
        if (s := self.sample()) is not None:
            self.job_ends.append(s)

    def _run(self, every: float) -> None:
        while not self._stop.wait(every):
            self.sample()

    def close(self) -> None:
        self._stop.set()
        self._thread.join()

    def summary(self) -> dict:
        """From the first job's end to the last's: growth, and the slope of a line through every job's end."""
        ends = np.array(self.job_ends)
        mb = [mb for _t, mb in self.samples]
        return {
            "start": float(ends[0, 1]) if len(ends) else None,
            "end": float(ends[-1, 1]) if len(ends) else None,
            "growth": float(ends[-1, 1] - ends[0, 1]) if len(ends) else None,
            "slope_per_h": float(np.polyfit(ends[:, 0] / 3600, ends[:, 1], 1)[0]) if len(ends) > 1 else None,
            "peak": max(mb) if mb else None,
            "at_job_ends": [[round(t, 1), round(mb, 2)] for t, mb in self.job_ends],
            "samples": [[round(t, 1), round(mb, 2)] for t, mb in self.samples],
        }


def rest(client: DaemonClient, seconds: float) -> dict:
    """The cell at rest for `seconds`, its status watched: the first fault, and when."""
    t0 = time.monotonic()
    while (elapsed := time.monotonic() - t0) < seconds:
        status = client.next_status()
        if status.fault is not None:
            return {"seconds": round(elapsed, 1), "fault": status.fault.message}
        time.sleep(min(1.0, max(0.0, seconds - elapsed)))
    return {"seconds": seconds, "fault": None}


def run_jobs(
    client: DaemonClient, daemon, seconds: float, runs: list[dict], on_end, jobs: int | None
) -> None:
    """The default job, again and again until `seconds` have passed (or `jobs` have run), into
    `runs`; a fault is reset and its job (paused by the reset) aborted; a fault at rest between jobs
    is reset too."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and (jobs is None or sum(r["id"] is not None for r in runs) < jobs):
        t0 = time.monotonic()
        status = client.next_status()
        if status.fault is not None:  # faulted at rest, between two jobs: counted, reset, go on
            runs.append({"id": None, "state": "idle fault", "fault": status.fault.message})
            client.command("reset")
            _wait_ready(client, daemon)
            continue
        started = client.command("start")
        status = _wait_job(client, started["job"], started["duration_s"] + FINAL_ALIGN_S, lambda _m: None)
        final = status.corrections.get("final") or {}
        runs.append(
            {
                "id": started["job"],
                "state": status.job.state,
                "final_alignment": final.get("state"),
                "seconds": round(time.monotonic() - t0, 1),
                "fault": status.fault.message if status.fault else None,
            }
        )
        if status.fault is not None:
            client.command("reset")
            client.command("abort")
            _wait_ready(client, daemon)
        on_end()


def record_size(cfg, path: Path, poses_fused: int) -> dict:
    """The run record on disk against its prediction, and the record's own cycle figures."""
    _header, cycles, events = read_record(path)
    files = {p.name: p.stat().st_size for p in path.iterdir()}
    # cycle slots on the loop's clock: a missed cycle leaves a slot without a row. The size is
    # predicted from the rows: missed cycles are the machine's (record_cycles.missed), and a loaded
    # 2-core machine missed 14 % of a 30 s run at 2 ms, which made a slot-based ratio 0.86
    slots = round((cycles["t_s"][-1] - cycles["t_s"][0]) / cfg.cycle_s) + 1 if len(cycles) else 0
    predicted = len(cycles) * CYCLE_DTYPE.itemsize + poses_fused * POSE_EVENT_BYTES + files["header.json"]
    total = sum(files.values())
    jitter = np.abs(cycles["jitter_us"].astype(float))
    return {
        "record": {
            "bytes": total,
            "files": files,
            "predicted_bytes": predicted,
            "ratio": total / predicted if predicted else None,
            "bytes_per_cycle": CYCLE_DTYPE.itemsize,
            "lost_rows": sum(e.get("lost_rows", 0) for e in events if e.get("kind") == "record_overflow"),
        },
        "record_cycles": {
            "rows": len(cycles),
            "slots": slots,
            "missed": slots - len(cycles),
            "jitter_p99_us": float(np.percentile(jitter, 99)) if len(jitter) else None,
        },
    }


def late_budget(cycles: dict, seconds: float, window_s: float, before: dict | None, after: dict | None):
    """The daemon's missed and late cycles against cyclictest's late wake-ups over the soak's length."""
    ct = [c for c in (before, after) if c is not None]
    if not ct:
        return None
    late = max(c["late"] for c in ct)
    return {
        "daemon_missed": cycles["missed"],
        "daemon_late": cycles["late"],
        "cyclictest_late_per_window": late,
        "allowed": round(2 * late * seconds / window_s) + 3,  # rt_loop.py's budget, scaled to the soak
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3600.0, help="run jobs for this long, s (default 3600)")
    ap.add_argument(
        "--jobs", type=int, help="stop after this many jobs (default: as many as --seconds allow)"
    )
    ap.add_argument("--idle", type=float, default=0.0, help="rest this long after ready, before the jobs, s")
    ap.add_argument("--busy", action="store_true", help="a process spins one core for the whole run")
    ap.add_argument("--pose-hz", type=float, default=10.0, help="vision poses per second (default 10)")
    ap.add_argument("--sigma-mm", type=float, default=0.05, help="pose position noise, 1 sigma, mm")
    ap.add_argument("--sigma-deg", type=float, default=0.01, help="pose pitch and yaw noise, 1 sigma, deg")
    ap.add_argument(
        "--cyclictest-s", type=float, help="cyclictest window before and after, s (default N/8, 5-30)"
    )
    ap.add_argument("--rss-every", type=float, default=5.0, help="RSS sample interval, s (default 5)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--config", help="cell config (default: the project's config/cell.yaml)")
    ap.add_argument("--keep", type=Path, metavar="DIR", help="run in DIR and keep it (config, logs, record)")
    ap.add_argument(
        "--drives",
        choices=("daemon", "process"),
        default="process",
        help="simulated drives in a process of their own (default) or inside the daemon",
    )
    error_args(ap)
    args = ap.parse_args(argv)
    # SIGTERM unwinds like an error: the daemon and the drives are stopped, not left running
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if args.drives == "process" and foreign_interfaces():  # not in a loopback-only namespace yet
        if not netns.available():
            ap.error("--drives process needs a loopback-only network namespace (unshare and ip)")
        argv = sys.argv[1:] if argv is None else argv
        return netns.run([sys.executable, str(Path(__file__).resolve()), *argv])
    ct_s = args.cyclictest_s or min(30.0, max(5.0, args.seconds / 8))
    base = load_config(args.config, overrides={"cycle_ms": CYCLE_MS})
    priority = max(base.gateway.rt_priority, 50)  # demo_config's priority
    before = cyclictest(CYCLE_MS * 1000, priority, ct_s)
    with tempfile.TemporaryDirectory(prefix="cellgate-soak-") as tmp:
        workdir = args.keep or Path(tmp)
        cfg_path = demo_config(base, workdir, drives_process=args.drives == "process")
        cfg = load_config(cfg_path)
        run = ["cellgate.main", "run", "--config", str(cfg_path)]
        drives = None
        if args.drives == "process":  # just below the loop's priority, as the demo runs them
            drives_cmd = ["cellgate.main", "drives", "--config", str(cfg_path)]
            drives = _spawn(workdir, "drives", drives_cmd, fifo=cfg.gateway.rt_priority - 5)
        daemon = _spawn(workdir, "gateway", run if drives else [*run, "--sim-drives"])
        rss = RssSampler(daemon.pid, args.rss_every)
        runs: list[dict] = []
        feed = status = error = idle = None
        spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if args.busy else None
        t0 = time.monotonic()
        try:
            with DaemonClient(cfg) as client:
                _wait_ready(client, daemon)
                idle = rest(client, args.idle) if args.idle > 0 else None
                plant = CellPlant(cfg, error_of(args))
                feed = PoseFeed(client.session, plant, args.pose_hz, args.sigma_mm, args.sigma_deg, args.seed)
                try:
                    run_jobs(client, daemon, args.seconds, runs, rss.job_end, args.jobs)
                except DaemonError as exc:
                    error = str(exc)
                finally:
                    feed.close()
                status = client.next_status()
        except DaemonError as exc:
            error = error or str(exc)
        finally:
            wall = time.monotonic() - t0
            if spinner is not None:
                spinner.kill()
                spinner.wait()
            rss.close()
            for proc in [daemon, *([drives] if drives else [])]:
                _stop(proc)
        counts = status.corrections if status else {}
        record = record_size(cfg, latest_record(workdir / "runs"), counts.get("fused", 0))
    after = cyclictest(CYCLE_MS * 1000, priority, ct_s)
    cycles = {k: status.cycle[k] for k in ("count", "late", "missed", "overruns", "held")} if status else None
    out = {
        "bench": "soak",
        "seconds": args.seconds,
        "wall_s": round(wall, 1),
        "cycle_ms": CYCLE_MS,
        "drives": args.drives,
        "busy_core": args.busy,
        "idle": idle,
        "jobs": {"run": len(runs), "by_outcome": dict(Counter(r["state"] for r in runs)), "runs": runs},
        "cycles": cycles,
        **record,
        "rss_mb": rss.summary(),
        "corrections": {
            "poses_published": feed.published if feed else 0,
            **{
                k: counts.get(k, 0)
                for k in ("applied", "fused", "rejected", "invalid", "replayed", "skipped")
            },
            "by_reason": counts.get("by_reason", {}),
        },
        "cyclictest": {"before": before, "after": after, "window_s": ct_s, "priority": priority},
        "late_budget": late_budget(cycles, wall, ct_s, before, after) if cycles else None,
        "daemon_exit": daemon.returncode,
        "error": error,
    }
    print(json.dumps(out))
    faulted = (
        error is not None
        or (idle or {}).get("fault") is not None
        or any(r["state"] == "faulted" or r["fault"] for r in runs)
    )
    return 1 if faulted else 0


if __name__ == "__main__":
    sys.exit(main())
