#!/usr/bin/env python3
"""Benchmark: the highest SYNC rate at which the simulated drives serve five axes with no missed
or late TPDO, on the host's python-can virtual bus (drives in-process, as `cellgate demo` runs
them) and inside User-Mode Linux on vcan0 (drives as a separate `cellgate drives` process).

    python tools/bench/drives.py [--seconds S] [--host-only | --uml-only]

A trial runs SYNC at one rate for S seconds with every node OPERATIONAL; a monitor bus times the
SYNCs and TPDOs as they arrive. Each SYNC must be answered by one TPDO1 from every axis (else it is
missed) within one SYNC period (else it is late). Rates go up until a trial fails. Prints ONE JSON.
"""

from __future__ import annotations

import argparse
import gc
import itertools
import json
import os
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

import can  # noqa: E402

from gateway.config import load_config  # noqa: E402

HOST_RATES = (250, 500, 1000, 1500, 2000, 3000, 4000, 6000)
UML_RATES = (50, 100, 125, 167, 200, 250, 333, 500)
WARMUP = 20  # SYNC periods ignored at the start of a trial


class Monitor(can.Listener):
    """Arrival times of SYNC and TPDO1 frames."""

    def __init__(self, tpdo_ids: set[int]) -> None:
        super().__init__()
        self.tpdo_ids, self.log, self.lock = tpdo_ids, [], threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        cid = msg.arbitration_id
        if cid == 0x80 or cid in self.tpdo_ids:
            with self.lock:
                self.log.append((time.perf_counter(), cid))

    def sync_jitter_p99(self, period: float) -> float:
        """p99 of |SYNC interval - period| as seen by the monitor, us."""
        with self.lock:
            syncs = [t for t, cid in self.log if cid == 0x80]
        dev = sorted(abs(b - a - period) for a, b in itertools.pairwise(syncs))
        return dev[int(0.99 * (len(dev) - 1))] * 1e6 if dev else 0.0

    def verdict(self, period: float) -> dict:
        """The n-th TPDO of each axis answers the n-th SYNC: missed if absent, late if a period after it."""
        with self.lock:
            log = list(self.log)
        syncs = [t for t, cid in log if cid == 0x80]
        missed = late = 0
        worst = 0.0
        for tid in self.tpdo_ids:
            answers = [t for t, cid in log if cid == tid]
            missed += max(0, len(syncs) - len(answers))
            for s, t in list(zip(syncs, answers))[WARMUP:]:
                worst = max(worst, t - s)
                late += t - s > period
        return {"syncs": len(syncs), "missed": missed, "late": late, "worst_response_us": round(worst * 1e6)}


def _sync_loop(bus: can.BusABC, rate: float, seconds: float, spin: bool) -> float:
    """SYNC to deadlines (sleep, then spin the last 200 us); returns the p99 lateness, us."""
    period, sync = 1.0 / rate, can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)
    start = time.perf_counter()
    late = []
    for k in range(int(seconds * rate)):
        deadline = start + k * period
        wait = deadline - time.perf_counter() - (0.0002 if spin else 0.0)
        if wait > 0:
            time.sleep(wait)
        while spin and time.perf_counter() < deadline:
            pass
        late.append(time.perf_counter() - deadline)
        bus.send(sync)
    late.sort()
    return late[int(0.99 * (len(late) - 1))] * 1e6


def _trial(make_bus, rate: float, seconds: float, tpdo_ids: set[int], spin: bool) -> dict:
    sender, monitor_bus = make_bus(), make_bus()
    monitor = Monitor(tpdo_ids)
    notifier = can.Notifier(monitor_bus, [monitor], 0.1)
    try:
        sender.send(can.Message(arbitration_id=0x000, data=[0x01, 0x00], is_extended_id=False))  # start all
        time.sleep(0.1)
        if spin:
            late_p99 = _sync_loop(sender, rate, seconds, spin)
        else:  # SocketCAN: the kernel's broadcast manager times the SYNC, as the gateway does
            task = sender.send_periodic(
                can.Message(arbitration_id=0x80, data=b"", is_extended_id=False), 1 / rate
            )
            time.sleep(seconds)
            task.stop()
            late_p99 = monitor.sync_jitter_p99(1.0 / rate)
        time.sleep(0.05)
        sender.send(can.Message(arbitration_id=0x000, data=[0x80, 0x00], is_extended_id=False))  # pre-op
        time.sleep(0.05)
    finally:
        notifier.stop()
        monitor_bus.shutdown()
        sender.shutdown()
    result = {"rate_hz": rate, **monitor.verdict(1.0 / rate), "sync_timing_p99_us": round(late_p99, 1)}
    result["ok"] = result["missed"] == 0 and result["late"] == 0 and result["syncs"] > WARMUP
    return result


def _sweep(make_bus, rates, seconds: float, tpdo_ids: set[int], spin: bool) -> dict:
    _trial(make_bus, rates[0], 0.5, tpdo_ids, spin)  # warm-up, discarded (first-run effects)
    trials, best = [], None
    for rate in rates:
        trial = _trial(make_bus, rate, seconds, tpdo_ids, spin)
        trials.append(trial)
        if not trial["ok"]:
            break
        best = rate
    return {"max_sync_hz": best, "trials": trials}


def _cost_per_sync(drives, channel: str, n: int = 500) -> float:
    """CPU time of one SYNC's work for every axis (latch, TPDOs, motor), called directly, us."""
    bus = can.Bus(interface="virtual", channel=channel)
    bus.send(can.Message(arbitration_id=0x000, data=[0x01, 0x00], is_extended_id=False))
    time.sleep(0.1)
    start = time.process_time()
    for _ in range(n):
        for drive in drives:
            drive._on_sync(0x80, b"", 0.0)
    cost = (time.process_time() - start) / n * 1e6
    bus.send(can.Message(arbitration_id=0x000, data=[0x80, 0x00], is_extended_id=False))
    bus.shutdown()
    return round(cost, 1)


def bench_host(seconds: float) -> dict:
    """Drives in this process on the python-can virtual bus (the embedded default's setup)."""
    from drives import DriveSet

    cfg = load_config()
    sys.setswitchinterval(0.0002)  # threads share one GIL: hand it over within 200 us, not 5 ms
    channel = f"bench-drives-{os.getpid()}"
    drives = DriveSet(cfg, can.Bus(interface="virtual", channel=channel)).start()
    gc.freeze()  # as `cellgate drives` does: no gen-2 collection pauses over the loaded dictionaries
    try:
        tpdo_ids = {0x180 + d.node.id for d in drives}
        cost = _cost_per_sync(drives, channel)
        out = _sweep(
            lambda: can.Bus(interface="virtual", channel=channel), HOST_RATES, seconds, tpdo_ids, True
        )
    finally:
        drives.stop()
        drives.bus.shutdown()
    return {"bus": "virtual (in-process)", "axes": len(tpdo_ids), "cpu_per_sync_us": cost, **out}


def bench_vcan(seconds: float) -> dict:
    """Inside UML: `cellgate drives` as its own process on vcan0, this process as the SYNC master."""
    cfg = load_config()
    tpdo_ids = {0x180 + a.node_id for _, a in cfg.axes.items()}
    from cellgate.commands.drives import spawn

    proc, _ = spawn(["--bus", "socketcan:vcan0"])
    try:
        out = _sweep(
            lambda: can.Bus(interface="socketcan", channel="vcan0"), UML_RATES, seconds, tpdo_ids, False
        )
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    return {"bus": "socketcan vcan0 in UML (separate process)", "axes": len(tpdo_ids), **out}


def bench_uml(seconds: float) -> dict:
    from tools import vcan

    reason = vcan.unavailable_reason()
    if reason is not None:
        return {"skipped": reason}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--inside", "--seconds", str(seconds)]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
    }
    result = vcan.run(cmd, cwd=REPO, env=env, timeout=600)
    try:
        return json.loads(result.stdout.strip().splitlines()[-1])["uml_vcan"]
    except (ValueError, IndexError, KeyError):
        return {"error": f"exit {result.returncode}: {result.stderr.strip().splitlines()[-1:]}"}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="length of each trial (default 2 s)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--host-only", action="store_true")
    group.add_argument("--uml-only", action="store_true")
    group.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)  # run by bench_uml
    args = parser.parse_args()
    if not args.seconds > 0:
        parser.error("--seconds must be > 0")
    out: dict = {"bench": "drives", "seconds_per_trial": args.seconds}
    if args.inside:
        out["uml_vcan"] = bench_vcan(args.seconds)
    else:
        if not args.uml_only:
            out["host_virtual"] = bench_host(args.seconds)
        if not args.host_only:
            out["uml_vcan"] = bench_uml(args.seconds)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
