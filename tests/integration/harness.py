"""Plumbing of the vcan integration tests: the UML session runner, the drives process, the daemon,
candump."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import pytest

from tools import vcan

REPO = Path(__file__).resolve().parents[2]
CYCLE_MS = 8.0  # relaxed cycle inside UML: clock reads are trapped syscalls, one virtual CPU
# The drives run SCHED_FIFO just below the gateway's loop (rt_priority 50), as real drives answer
# within their cycle whatever the PC does. At normal priority they shared UML's one CPU with the
# tests' client processes and fell 27 SYNCs behind, then silent for 51 cycles, mid-job.
DRIVES_FIFO = 45
# The whole UML run (every vcan test, reruns included): 12-20 min on this 2-core VM; past this one
# slow day loses every result at once (2026-12-25: 1200 s ran out with three tests still rerunning).
UML_TIMEOUT_S = 1800.0


def try_fifo(priority: int) -> bool:
    """Make the calling thread SCHED_FIFO at `priority` where permitted (root inside UML; on a host
    with its own vcan0, perhaps not: then the tests run under the normal scheduler)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return False
    return True


def end(proc: subprocess.Popen, sig: int, timeout: float) -> int:
    """Send `sig` to a running process, wait up to `timeout` s, then SIGKILL; its exit status."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def vcan_present() -> bool:
    """A SocketCAN vcan0 exists here (inside the harness's UML, or a Linux host with CAN)."""
    return Path("/sys/class/net/vcan0").exists()


_results_key = pytest.StashKey[dict]()
summary_key = pytest.StashKey[list]()
"""Lines about the UML run for the terminal summary (written during a test they would be captured)."""


def uml_session_results(config: pytest.Config, nodeids: list[str]) -> dict[str, tuple[str, str]]:
    """Boot UML once per session, run `nodeids` inside, and map each nodeid to (outcome, text)."""
    cached = config.stash.get(_results_key, None)
    if cached is not None:
        return cached
    reason = vcan.unavailable_reason()
    if reason is not None:
        results = {nid: ("unavailable", reason) for nid in nodeids}
    else:
        results = _run_inside(config, nodeids)
    config.stash[_results_key] = results
    return results


def _run_inside(config: pytest.Config, nodeids: list[str]) -> dict[str, tuple[str, str]]:
    with tempfile.TemporaryDirectory(prefix="cellgate-junit-") as tmp:
        junit = Path(tmp) / "inner.xml"
        cmd = [sys.executable, "-m", "pytest", "-q", "-m", "vcan", "-p", "no:cacheprovider"]
        cmd += ["-o", "junit_family=xunit2", f"--junitxml={junit}", *nodeids]
        env = {
            **os.environ,
            "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
        }
        started = time.monotonic()
        result = vcan.run(cmd, cwd=config.rootpath, env=env, timeout=UML_TIMEOUT_S)
        took = time.monotonic() - started
        log = Path(tmp) / "out"
        log.write_text(result.stdout + result.stderr)
        summary = (result.stdout + result.stderr).strip().splitlines()[-1:] or ["(no output)"]
        lines = [f"UML run of {len(nodeids)} tests took {took:.0f} s: {summary[0]}"]
        if junit.exists():  # the host's --durations sees one proxy hold all of it
            lines += [f"{seconds:7.1f} s  {name}" for seconds, name in _slowest(junit)]
        config.stash[summary_key] = lines
        if not junit.exists():
            text = (result.stderr or result.stdout).strip().splitlines()[-12:]
            kind = "unavailable" if result.returncode == vcan.HARNESS_FAILED else "error"
            return {nid: (kind, f"exit {result.returncode}: " + " | ".join(text)) for nid in nodeids}
        return _parse_junit(junit, nodeids)


def _junit_key(nodeid: str) -> tuple[str, str]:
    """(classname, name) as pytest's junit XML spells a nodeid."""
    path, *rest = nodeid.split("::")
    parts = [path.removesuffix(".py").replace("/", "."), *rest[:-1]]
    return ".".join(parts), rest[-1]


def _slowest(junit: Path, count: int = 8) -> list[tuple[float, str]]:
    """(seconds, name) of the UML run's slowest tests, from its junit XML."""
    cases = [(float(c.get("time", 0)), c.get("name", "")) for c in ET.parse(junit).iter("testcase")]
    return sorted(cases, reverse=True)[:count]


def _parse_junit(junit: Path, nodeids: list[str]) -> dict[str, tuple[str, str]]:
    by_key: dict[tuple[str, str], tuple[str, str]] = {}
    for case in ET.parse(junit).iter("testcase"):
        outcome, text = "passed", ""
        for tag in ("failure", "error", "skipped"):
            el = case.find(tag)
            if el is not None:
                outcome = {"failure": "failed", "error": "error", "skipped": "skipped"}[tag]
                if tag == "skipped" and el.get("type") == "pytest.xfail":
                    outcome = "xfailed"  # an expected failure, reported as such on the host
                text = (el.get("message") or "") + ("\n" + el.text if el.text and tag != "skipped" else "")
                break
        by_key[(case.get("classname", ""), case.get("name", ""))] = (outcome, text.strip())
    return {
        nid: by_key.get(_junit_key(nid), ("missing", "no result in the UML run's junit XML"))
        for nid in nodeids
    }


# ----- processes used by the tests inside UML ----------------------------------------------------


@dataclass
class Frame:
    t: float
    can_id: int
    data: bytes


class Candump:
    """`candump -L vcan0` into a log file for the duration of a test (line-buffered, read while it runs)."""

    def __init__(self, path: Path, channel: str = "vcan0") -> None:
        self.path, self.channel = path, channel
        self.proc: subprocess.Popen | None = None
        self._frames: list[Frame] = []
        self._offset = 0  # bytes of the log parsed into _frames

    def start(self) -> Candump:
        self._file = self.path.open("wb")
        self.proc = subprocess.Popen(
            ["stdbuf", "-oL", "candump", "-L", "-r", "8388608", self.channel],
            stdout=self._file,
            stderr=subprocess.DEVNULL,
        )
        time.sleep(0.2)  # candump has bound its socket (-r: a large receive buffer, no drops under load)
        return self

    def stop(self) -> None:
        if self.proc is not None:
            end(self.proc, signal.SIGINT, 3)
        self._file.close()

    def frames(self, through: float | None = None, timeout: float = 30.0) -> list[Frame]:
        """Frames logged so far (`(time) vcan0 ID#DATA` lines); with `through` (a time.time()), once
        the log holds a frame received at or after it, waiting up to `timeout` s: candump runs under
        the normal scheduler and may lag the bus by seconds, and a log that stops early reads as a
        bus gone quiet."""
        deadline = time.monotonic() + timeout
        while True:
            out = self._read()
            if through is None or (out and out[-1].t >= through) or time.monotonic() > deadline:
                return out
            time.sleep(0.05)

    def _read(self) -> list[Frame]:
        """Every frame logged so far: the lines added since the last read are parsed (a job's log
        is 80 000 lines, and parsing it all again each time took seconds inside UML)."""
        self._file.flush()
        with self.path.open("rb") as f:
            f.seek(self._offset)
            chunk = f.read()
        whole = chunk.rfind(b"\n") + 1  # a line candump is still writing waits for the next read
        self._offset += whole
        for line in chunk[:whole].decode().splitlines():
            parts = line.split()
            if len(parts) != 3 or "#" not in parts[2]:
                continue
            ident, _, data = parts[2].partition("#")
            self._frames.append(Frame(float(parts[0].strip("()")), int(ident, 16), bytes.fromhex(data)))
        return list(self._frames)

    def cob_ids(self, expect: set[int] = frozenset(), timeout: float = 30.0) -> set[int]:
        """The COB-IDs logged so far; waiting up to `timeout` s for `expect` among them (candump runs
        under the normal scheduler, below the drives and the master, and may lag the bus by seconds)."""
        deadline = time.monotonic() + timeout
        while not expect <= (ids := {f.can_id for f in self.frames()}) and time.monotonic() < deadline:
            time.sleep(0.1)
        return ids


class Cyclictest:
    """cyclictest (rt-tests) beside a test, at the loop's period and SCHED_FIFO priority: what the
    machine itself does to a thread like the loop's over the same seconds (`summary()` after stop)."""

    HIST_US = 1_000_000  # latencies above 1 s count as histogram overflows; `max` stays exact

    def __init__(self, path: Path, period_ms: float, priority: int) -> None:
        self.path, self.period_ms, self.priority = path, period_ms, priority
        self.proc: subprocess.Popen | None = None

    def start(self) -> Cyclictest:
        cmd = ["cyclictest", "-q", "-m", "-t1", "-i", str(round(self.period_ms * 1000))]
        cmd += ["-p", str(self.priority), "-h", str(self.HIST_US), f"--json={self.path}"]
        with contextlib.suppress(FileNotFoundError):  # no rt-tests: summary() says so
            self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return self

    def stop(self) -> None:
        if self.proc is not None:
            end(self.proc, signal.SIGINT, 10)  # it writes its JSON on the way out

    def summary(self, over_ms: tuple[float, ...]) -> str:
        """One line: wake-ups, max latency, and how many were later than each of `over_ms`."""
        try:
            t = json.loads(self.path.read_text())["thread"]["0"]
        except (OSError, ValueError, KeyError) as exc:
            return f"cyclictest beside: no result ({exc})"
        hist = {int(k): int(v) for k, v in t["histogram"].items()}
        over = ", ".join(
            f"{sum(n for us, n in hist.items() if us > ms * 1000)} later than {ms:g} ms" for ms in over_ms
        )
        return (
            f"cyclictest beside (FIFO {self.priority}, {self.period_ms:g} ms): {t['cycles']} wake-ups, "
            f"max {t['max'] / 1000:.1f} ms, {over}"
        )


@contextlib.contextmanager
def daemon_process(cfg_path: Path, workdir: Path, ready_s: float = 120.0):
    """`cellgate run --config cfg_path`, ready (its stderr in workdir/daemon.err), as a Popen; at
    the end, set-up failed or not, SIGTERM and up to 30 s to exit, then SIGKILL. Its returncode
    tells afterwards whether it exited cleanly."""
    err = workdir / "daemon.err"
    with err.open("w+") as log:
        daemon = subprocess.Popen(
            [sys.executable, "-m", "cellgate.main", "run", "--config", str(cfg_path)], cwd=REPO, stderr=log
        )
        try:
            deadline = time.monotonic() + ready_s
            while '"msg": "ready"' not in err.read_text():
                assert daemon.poll() is None, err.read_text()[-3000:]
                assert time.monotonic() < deadline, "daemon not ready"
                time.sleep(0.2)
            yield daemon
        finally:
            end(daemon, signal.SIGTERM, 30)


class DrivesProcess:
    """A `cellgate drives` process on vcan0 (all configured axes), with its stdin runtime control."""

    def __init__(
        self, args: list[str], log: Path, config: str | None = None, fifo: int = DRIVES_FIFO
    ) -> None:
        """fifo > 0: the process runs SCHED_FIFO at that priority; 0: normal scheduling."""
        self.args, self.log, self.config, self.fifo = args, log, config, fifo
        self.proc: subprocess.Popen | None = None
        self.ready: dict = {}
        self._lines: list[str] = []
        self._cond = threading.Condition()

    def start(self, timeout: float = 60.0) -> DrivesProcess:
        cmd = [sys.executable, "-m", "cellgate.main", "drives", "--bus", "socketcan:vcan0"]
        cmd += ["--cycle-ms", str(CYCLE_MS), *(["--config", self.config] if self.config else []), *self.args]
        env = {
            **os.environ,
            "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
        }
        self._err = self.log.open("wb")
        fifo = self.fifo
        self.proc = subprocess.Popen(
            cmd,
            cwd=REPO,
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._err,
            text=True,
            preexec_fn=(lambda: try_fifo(fifo)) if fifo > 0 else None,
        )
        threading.Thread(target=self._read, daemon=True).start()
        line = self._next_line(timeout)
        if line is None:
            self.stop()
            raise RuntimeError(f"cellgate drives did not become ready: {self.log.read_text()[-2000:]}")
        self.ready = json.loads(line)
        return self

    def _read(self) -> None:
        for line in self.proc.stdout:
            with self._cond:
                self._lines.append(line.strip())
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def _next_line(self, timeout: float) -> str | None:
        end = time.monotonic() + timeout
        with self._cond:
            while not self._lines:
                left = end - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._lines):
                    return None
                self._cond.wait(min(left, 0.5))
            return self._lines.pop(0)

    def control(self, line: str, timeout: float = 10.0) -> str:
        """Send one runtime-control command on stdin; returns the one-line reply."""
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        reply = self._next_line(timeout)
        if reply is None:
            raise RuntimeError(f"no reply from cellgate drives to {line!r}")
        return reply

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM and wait: returns the exit status (0 = clean)."""
        if self.proc is None:
            return 0
        status = end(self.proc, signal.SIGTERM, timeout)
        self._err.close()
        return status
