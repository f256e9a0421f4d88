"""Benchmark of the gateway's real-time loop: master, PDO traffic and SYNC for five axes, on the host.

    python tools/bench/rt_loop.py [--seconds N] [--rt-priority P] [--drives process|thread]
        [--spin-us US] [--read-us US] [--trace DIR]

For each cycle (2 ms, then 1 ms) the gateway's own Master and RtLoop boot, configure and enable the
simulated drives, then stream moves back and forth on every axis for N seconds (default 60). The drives
run as a separate `cellgate drives` process on python-can's udp_multicast bus, inside a network
namespace that holds loopback alone (cellgate.netns; the benchmark re-executes itself there), as
they would on a real bus: their Python work does not compete for the loop's GIL. `--drives
thread` (or where no namespace can be made) puts them in this process on the virtual bus.
Prints one JSON object:

    {"2ms": {"jitter_us": {"p50", "p99", "max"}, "late": N, "missed": N, "cpu_share": x, ...},
     "1ms": {...}, "drives": "..."}

jitter: |SYNC send time - its ideal time|; late: cycles whose RPDOs were not all written by their
SYNC's ideal time; missed: cycle slots without a SYNC; cpu_share: the loop thread's CPU time over
wall time (the spin before each deadline is most of it); host_steal_ms: CPU time the hypervisor
took from this machine during the measurement (/proc/stat steal; null where there is none to
read): on a virtual machine the SYNCs that went late or missing are mostly there. The virtual
bus has no bit time: the bus budget (gateway.busload) is reported beside, and says 1 ms does not
fit five axes on 1 Mbit/s.

The machine's own limit, side by side: cyclictest (Debian rt-tests) runs at the same period and
SCHED_FIFO priority beside the loop, over the same measured seconds, and for up to 30 s right
before and right after it. Each cycle's object gets `cyclictest` ({"before", "beside", "after"}:
p50/p99/max wake-up latency, us, and the wake-ups later than a quarter period), `p99_ratio` (the
loop's p99 jitter over cyclictest's p99 beside it) and `late_budget` (twice cyclictest's late
wake-ups beside it plus 3, against the loop's late + missed). The host's preemption bursts come
and go within seconds (docs/benchmarks.md), so only the run beside the loop saw the same ones;
before and after are kept for the picture. Without cyclictest on the PATH those fields are null.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from cellgate import netns
from cellgate.commands.drives import spawn
from drives.driveset import DriveSet
from gateway.busload import bus_load
from gateway.canbus import MULTICAST_GROUP, foreign_interfaces, open_bus
from gateway.config import AXIS_NAMES, ConfigError, load_config
from gateway.master import Master, MasterError
from gateway.master.layout import layout_of
from gateway.rt.clock import set_threads_realtime
from gateway.rt.loop import Job, RtLoop
from gateway.rt.stats import CycleStats
from gateway.trajectory import Plan, plan_joint_move

SYNC_LOSS_PERIODS = 1000


def back_and_forth(cfg, q_start, seconds: float) -> list[Plan]:
    """Jerk-limited rest-to-rest moves between two mid-travel points, for at least `seconds`.

    Planned at a third of every axis's vmax, so the drives' following lag stays well inside the
    gateway's windows: a fault would stop the job and the benchmark would time a standstill.
    """
    slow = cfg.model_copy(
        update={"axes": {n: a.model_copy(update={"vmax": a.vmax / 3}) for n, a in cfg.axes.items()}}
    )
    vmax = np.array([slow.axes[a].vmax for a in AXIS_NAMES])
    a = np.array([100.0, 0.0, 50.0, 50.0, 0.0])
    b = a + 0.5 * vmax  # half a second's travel at the reduced vmax on every axis
    phases = [plan_joint_move(slow, q_start, a)]
    while sum(p.duration for p in phases) < seconds:
        phases.append(plan_joint_move(slow, *((a, b) if len(phases) % 2 else (b, a))))
    return phases


def start_drives(cfg, in_process: bool):
    """The simulated drives: a DriveSet here, or a `cellgate drives` process (returns its Popen)."""
    if in_process:
        return DriveSet(cfg, open_bus(cfg.can)).start()
    args = ["--bus", f"udp_multicast:{MULTICAST_GROUP}", "--cycle-ms", f"{cfg.cycle_ms:g}"]
    return spawn([*args, "--sync-loss-periods", str(SYNC_LOSS_PERIODS)])[0]


def host_steal_ms() -> int | None:
    """CPU time the hypervisor took from this virtual machine, all CPUs, ms (/proc/stat "steal")."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
        return int(fields[8]) * 1000 // os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def stop_drives(drives) -> None:
    if isinstance(drives, DriveSet):
        drives.stop()
    else:
        drives.terminate()
        drives.wait(timeout=10)


def run(
    cycle_ms: float,
    seconds: float,
    rt_priority: int,
    in_process: bool,
    timing: dict,
    trace: Path | None = None,
    beside=None,
) -> dict:
    """The loop's figures over `seconds` of streaming; `beside()` (if given) runs in a thread over
    the same seconds and its result is returned as "beside"."""
    cfg = load_config(
        overrides={
            "cycle_ms": cycle_ms,
            "can": {"interface": "virtual", "channel": f"bench-{cycle_ms}"}
            if in_process
            else {"interface": "udp_multicast", "channel": MULTICAST_GROUP},
            "gateway": {
                "rt_priority": rt_priority,
                "overrun_limit": 1000000,
                "feedback_loss_cycles": 1000000,
                "enable_timeout_s": 2.0,  # the benchmark measures the cycle, not the enable latency
                **timing,
            },
            "drives": {"sync_loss_periods": SYNC_LOSS_PERIODS},
        }
    )
    drives = start_drives(cfg, in_process)
    master = Master(cfg).open()
    try:
        master.boot()
        master.configure()
        master.start()
        master.start_heartbeat()
        loop = RtLoop(cfg, master)
        thread = threading.Thread(target=loop.run, name="rt-loop")
        thread.start()
        if rt_priority > 0:  # the CAN threads just below the loop, as the daemon does
            set_threads_realtime(max(1, rt_priority - 1), skip={thread.native_id})
        try:
            master.enable()
        except MasterError as exc:
            loop.stop()
            thread.join()
            return {"error": str(exc)}
        while loop.state != "IDLE":
            time.sleep(0.01)
        loop.start_job(Job("bench", back_and_forth(cfg, loop.current_q(), seconds + 1.0), id=1))
        time.sleep(0.5)
        loop.stats = CycleStats(capacity=int(seconds / cfg.cycle_s) + 1000)
        steal0 = host_steal_ms()
        meanwhile: list = []
        if beside is not None:
            watcher = threading.Thread(target=lambda: meanwhile.append(beside()), name="beside")
            watcher.start()
        time.sleep(seconds)
        summary = loop.stats.summary()
        if beside is not None:
            watcher.join()
        steal = host_steal_ms()
        if trace is not None:
            jitter, busy = loop.stats.history()
            np.savetxt(
                trace,
                np.column_stack([jitter, busy]),
                fmt="%.2f",
                delimiter=",",
                header="jitter_us,busy_us",
                comments="",
            )
        fault = loop.fault.message if loop.fault is not None else None
        moving = loop.state == "RUNNING"
        loop.stop()
        thread.join()
    finally:
        master.close()
        stop_drives(drives)
    load = bus_load(layout_of(cfg), 5, cycle_ms, cfg.can.bitrate)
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
        "moving_at_end": moving,
        "fault": fault,
        "host_steal_ms": None if steal is None or steal0 is None else steal - steal0,
        "beside": meanwhile[0] if meanwhile else None,
    }


def cyclictest(period_us: float, priority: int, seconds: float) -> dict | None:
    """cyclictest's wake-up latency at this period and priority (None if it is not installed)."""
    exe = shutil.which("cyclictest")
    if exe is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ct.json"
        cmd = [exe, "-q", "-m", "-t1", "-i", str(round(period_us)), "-D", str(max(1, round(seconds)))]
        cmd += ["-h", str(max(1000, 20 * round(period_us))), f"--json={out}"]
        if priority > 0:
            cmd += ["-p", str(priority)]
        subprocess.run(cmd, capture_output=True, check=False, timeout=seconds + 30)
        if not out.exists():
            return None
        hist = json.loads(out.read_text())["thread"]["0"]["histogram"]
    lat = np.repeat(np.array([int(k) for k in hist], float), [int(v) for v in hist.values()])
    if not len(lat):
        return None
    return {
        "p50_us": float(np.percentile(lat, 50)),
        "p99_us": float(np.percentile(lat, 99)),
        "max_us": float(lat.max()),
        "late": int((lat > period_us / 4).sum()),
        "samples": len(lat),
    }


def side_by_side(loop: dict, before: dict | None, beside: dict | None, after: dict | None) -> dict:
    """The loop's figures against cyclictest's over the same seconds (`beside`; before and after it
    where cyclictest could not run beside)."""
    ref = [beside] if beside is not None else [c for c in (before, after) if c is not None]
    if not ref:
        return {"cyclictest": None, "p99_ratio": None, "late_budget": None}
    p99 = max(c["p99_us"] for c in ref)
    late = max(c["late"] for c in ref)
    return {
        "cyclictest": {"before": before, "beside": beside, "after": after},
        "p99_ratio": loop["jitter_us"]["p99"] / p99 if p99 > 0 else None,
        "late_budget": {"loop_late_missed": loop["late"] + loop["missed"], "allowed": 2 * late + 3},
    }


def run_side_by_side(cycle_ms: float, seconds: float, priority: int, *args) -> dict:
    ct_seconds = min(seconds, 30.0)
    before = cyclictest(cycle_ms * 1000, priority, ct_seconds)

    def watch() -> dict | None:
        return cyclictest(cycle_ms * 1000, priority, seconds)

    loop = run(cycle_ms, seconds, priority, *args, beside=watch)
    if "error" in loop:  # the drives did not enable: nothing was measured
        return loop
    beside = loop.pop("beside")
    after = cyclictest(cycle_ms * 1000, priority, ct_seconds)
    return {**loop, **side_by_side(loop, before, beside, after)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--seconds", type=float, default=60.0, help="measured seconds per cycle time (default 60)"
    )
    parser.add_argument(
        "--rt-priority", type=int, default=50, help="SCHED_FIFO priority, 0 = off (default 50)"
    )
    parser.add_argument(
        "--drives",
        choices=("process", "thread"),
        default="process",
        help="simulated drives in their own process on udp_multicast (default) or in this one",
    )
    parser.add_argument(
        "--cycle-ms", type=float, nargs="+", default=[2.0, 1.0], help="cycle times to run, ms (default 2 1)"
    )
    parser.add_argument(
        "--spin-us", type=float, help="spin this long before each SYNC, us (default gateway.spin_us)"
    )
    parser.add_argument(
        "--read-us", type=float, help="read the bus this long before each SYNC, us (default gateway.read_us)"
    )
    parser.add_argument(
        "--trace",
        type=Path,
        metavar="DIR",
        help="write each measured cycle's signed jitter and busy time, us, to DIR/rt_loop_<cycle>.csv",
    )
    args = parser.parse_args()
    how = "in this process, on the virtual bus"
    if args.drives == "process":
        if foreign_interfaces():  # not inside the loopback-only namespace yet: go there
            if not netns.available():
                print("rt_loop: no loopback-only network namespace here; drives in-process", file=sys.stderr)
                args.drives = "thread"
            else:
                sys.exit(netns.run([sys.executable, str(Path(__file__).resolve()), *sys.argv[1:]]))
        else:
            how = "separate process, udp_multicast on loopback (private network namespace)"
    in_process = args.drives == "thread"
    if args.trace is not None:
        args.trace.mkdir(parents=True, exist_ok=True)
    try:
        out = {
            f"{c:g}ms": run_side_by_side(
                c,
                args.seconds,
                args.rt_priority,
                in_process,
                {k: v for k, v in (("spin_us", args.spin_us), ("read_us", args.read_us)) if v is not None},
                args.trace / f"rt_loop_{c:g}ms.csv" if args.trace else None,
            )
            for c in args.cycle_ms
        }
    except ConfigError as exc:  # e.g. --read-us outside (spin_us, cycle)
        print(f"rt_loop: {exc}", file=sys.stderr)
        sys.exit(2)
    out["drives"] = how
    print(json.dumps(out))


if __name__ == "__main__":
    main()
