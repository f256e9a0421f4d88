"""Benchmark of the gateway's real-time loop: master, PDO traffic and SYNC for five axes, on the host.

    python tools/bench/rt_loop.py [--seconds N] [--rt-priority P]

For each cycle (2 ms, then 1 ms) the simulated drives run in this process on python-can's virtual
bus; the gateway's own Master and RtLoop boot, configure and enable them, then stream a slow
sinusoid on every axis for N seconds (default 60). Prints one JSON object:

    {"2ms": {"jitter_us": {"p50", "p99", "max"}, "late": N, "missed": N, "cpu_share": x, ...},
     "1ms": {...}, "scheduling": "..."}

jitter: |SYNC send time - its ideal time|; late: cycles whose RPDOs were not all written by their
SYNC's ideal time; missed: cycle slots without a SYNC; cpu_share: the loop thread's CPU time over
wall time (the spin before each deadline is most of it). The virtual bus has no bit time: the
bus budget (gateway.busload) is reported beside, and says 1 ms does not fit five axes on 1 Mbit/s.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from drives.driveset import DriveSet
from gateway.busload import bus_load
from gateway.config import AXIS_NAMES, load_config
from gateway.kinematics import PosePlatform
from gateway.master import Master
from gateway.master.layout import LAYOUTS
from gateway.rt.clock import set_threads_realtime
from gateway.rt.loop import Job, RtLoop
from gateway.rt.motion import JointMove
from gateway.rt.stats import CycleStats


def sinusoid(cfg, platform: PosePlatform, seconds: float) -> JointMove:
    """A slow sine on every axis around a mid-travel point, within a tenth of each axis's vmax."""
    n = round(seconds / cfg.cycle_s) + 1
    t = np.arange(n) * cfg.cycle_s
    vmax = np.array([cfg.axes[a].vmax for a in AXIS_NAMES])
    period = 4.0
    amp = 0.1 * vmax * period / (2 * np.pi)
    q = amp * (1 - np.cos(2 * np.pi * t[:, None] / period))
    q = q + np.array([100.0, 0.0, 50.0, 50.0, 0.0]) * np.minimum(1.0, t[:, None] / 2.0) ** 2
    return JointMove(cfg.cycle_s, q, platform.forward(q))


def run(cycle_ms: float, seconds: float, rt_priority: int) -> dict:
    channel = f"bench-{cycle_ms}"
    cfg = load_config(
        overrides={
            "cycle_ms": cycle_ms,
            "can": {"channel": channel},
            "gateway": {
                "rt_priority": rt_priority,
                "overrun_limit": 1000000,
                "feedback_loss_cycles": 1000000,
            },
            "drives": {"sync_loss_periods": 1000},
        }
    )
    drives = DriveSet(cfg, can.Bus(interface="virtual", channel=channel)).start()
    master = Master(cfg, can.Bus(interface="virtual", channel=channel)).open()
    try:
        master.boot()
        master.configure()
        master.start()
        master.start_heartbeat()
        loop = RtLoop(cfg, master)
        thread = threading.Thread(target=loop.run, name="rt-loop")
        thread.start()
        master.enable()
        while loop.state != "IDLE":
            time.sleep(0.01)
        if rt_priority > 0:
            set_threads_realtime(max(1, rt_priority - 1), skip={thread.native_id})
        plan = sinusoid(cfg, loop.platform, seconds + 1.0)
        loop.start_job(Job("bench", [plan], id=1))
        time.sleep(0.5)
        loop.stats = CycleStats(capacity=int(seconds / cfg.cycle_s) + 1000)
        time.sleep(seconds)
        summary = loop.stats.summary()
        loop.stop()
        thread.join()
    finally:
        master.close()
        drives.stop()
    load = bus_load(LAYOUTS[cfg.gateway.pdo_layout], 5, cycle_ms, cfg.can.bitrate)
    return {
        "jitter_us": {k: round(v, 2) for k, v in summary["jitter_us"].items()},
        "late": summary["late"],
        "missed": summary["missed"],
        "cpu_share": round(summary["cpu_share"], 3),
        "cycles": summary["cycles"],
        "overruns": summary["overruns"],
        "busy_us": {k: round(v, 1) for k, v in summary["busy_us"].items()},
        "bus_load_worst": round(load.worst_share, 3),
        "scheduling": loop.scheduling,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--seconds", type=float, default=60.0, help="measured seconds per cycle time (default 60)"
    )
    parser.add_argument(
        "--rt-priority", type=int, default=50, help="SCHED_FIFO priority, 0 = off (default 50)"
    )
    args = parser.parse_args()
    out = {f"{c:g}ms": run(c, args.seconds, args.rt_priority) for c in (2.0, 1.0)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
