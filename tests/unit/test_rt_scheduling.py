"""The daemon's scheduling: helpers just below the loop, compute threads never real-time.

A job's planning started from a SCHED_FIFO thread (the daemon's Zenoh callbacks are) inherited
SCHED_FIFO 49 and took 260 ms of CPU, starving the drives' process below it.
"""

from __future__ import annotations

import os
import threading

import pytest

from gateway.rt.clock import compute_thread, set_threads_realtime


def _fifo_allowed() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except OSError:
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


pytestmark = pytest.mark.skipif(not _fifo_allowed(), reason="SCHED_FIFO not permitted here")


def test_a_compute_thread_started_by_a_real_time_thread_runs_under_the_normal_scheduler():
    seen, release = {}, threading.Event()

    def work() -> None:
        seen["policy"] = os.sched_getscheduler(0)
        release.wait(5.0)

    def realtime_parent() -> None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        child = compute_thread(work, "plan")
        child.start()
        seen["child"] = child

    parent = threading.Thread(target=realtime_parent)
    parent.start()
    parent.join(5.0)
    child = seen["child"]
    try:
        others = {t.native_id for t in threading.enumerate() if t is not child}  # left as they are
        changed = set_threads_realtime(10, skip=others)  # as the daemon does once its threads run
        assert os.sched_getscheduler(child.native_id) == os.SCHED_OTHER
    finally:
        release.set()
        child.join(5.0)
    assert seen["policy"] == os.SCHED_OTHER
    assert changed == 0
