"""Shared fixtures: the default cell config, a correction worker fed by hand; a guard that no
thread or process a test module started outlives it."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import pytest

from gateway.config import CellConfig, load_config


@pytest.fixture(scope="session")
def cfg() -> CellConfig:
    """The project's default cell (config/cell.yaml)."""
    return load_config()


@pytest.fixture
def correction_worker(cfg):
    """(CorrectionWorker, Counter): the daemon's vision-pose intake on a stand-in corrector that
    counts what reaches it (`handled`) and what is refused before (`invalid`, `replayed`)."""
    from gateway.daemon.corrections import CorrectionWorker

    counts = Counter()
    corrector = SimpleNamespace(
        cfg=cfg,
        refuse=lambda kind, reason: counts.update([kind]),
        handle=lambda message, now: counts.update(["handled"]),
        tick=lambda now: None,
    )
    session = SimpleNamespace(declare_subscriber=lambda key, cb: SimpleNamespace(undeclare=lambda: None))
    worker = CorrectionWorker(corrector, session)
    yield worker, counts
    worker.close()


KEPT_FOR_LIFE = ("multiprocessing.resource_tracker", "multiprocessing.forkserver")
"""Children that Python keeps until the interpreter exits (a spawned process pool starts them)."""


def _live_children() -> list[tuple[int, str]]:
    """(pid, command) of this process's children that have not exited (zombies and KEPT_FOR_LIFE
    aside)."""
    found = []
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            text = (proc / "stat").read_text()
            cmdline = (proc / "cmdline").read_bytes().decode(errors="replace")
        except OSError:  # exited meanwhile
            continue
        name, rest = text[text.index("(") + 1 : text.rindex(")")], text[text.rindex(")") + 2 :].split()
        if int(rest[1]) != os.getpid() or rest[0] == "Z" or any(k in cmdline for k in KEPT_FOR_LIFE):
            continue
        found.append((int(proc.name), name))
    return found


@pytest.fixture(scope="module", autouse=True)
def nothing_outlives_its_module():
    """A thread or child process left running by a module fails it, and the process is killed.

    A loop thread left behind by a failed set-up kept spinning through the rest of a CI run: every
    later cycle test overran, and the interpreter then waited on it at exit until CI's time ran out.
    """
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 5.0  # threads told to stop may take a cycle or a join to end
    while True:
        threads = [t.name for t in threading.enumerate() if t not in before and t.is_alive()]
        children = _live_children()
        if not (threads or children) or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    for pid, _ in children:
        with contextlib.suppress(ProcessLookupError):  # it may have exited meanwhile
            os.kill(pid, signal.SIGKILL)
    if threads or children:
        pytest.fail(f"left running by this module: threads {threads}, processes {children}", pytrace=False)
