"""`cellgate run`: the long-running gateway daemon (systemd unit: config/cellgate.service).

Boots and configures the drives, enables them, streams a target to every axis every cycle (holding
position when no job runs), answers commands on Zenoh and publishes its status. Logs are JSON
lines on stderr (journald keeps them as they are). SIGTERM or SIGINT: controlled stop of any
motion, drives disabled, clean exit with status 0.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import signal
import sys
import threading
import time

from gateway.config import CellConfig
from gateway.messaging import open_session
from gateway.rt.clock import lock_memory, set_threads_realtime

from .corrections import CorrectionWorker
from .gateway import Gateway
from .service import ZenohService

log = logging.getLogger("gateway.daemon")


class JsonLines(logging.Formatter):
    """One JSON object per record: t, level, logger, msg and the record's structured `fields`."""

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "t": round(record.created, 6),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        fields = getattr(record, "fields", None)
        if fields:
            out.update(fields)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def setup_logging(level: int = logging.INFO) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonLines())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)
    logging.getLogger("canopen").setLevel(logging.WARNING)
    logging.getLogger("can").setLevel(logging.WARNING)


def _helpers_realtime(cfg: CellConfig, gateway: Gateway) -> None:
    """Every thread but the loop's just below the loop's priority: a helper thread preempted while it
    holds the GIL stalls the loop (priority inversion through the GIL), and the gateway's heartbeat
    producer, Zenoh's threads, the workers and simulated drives must keep their pace."""
    if cfg.gateway.rt_priority > 0:
        set_threads_realtime(cfg.gateway.rt_priority - 1, skip={gateway.loop_thread_id})


MMAP_THRESHOLD = 128 * 1024
"""glibc's M_MMAP_THRESHOLD, fixed: blocks from this size up (numpy arrays of plans, replans and
the estimator's fits) are mapped and unmapped one by one. By default the threshold rises with each
large block freed, up to 32 MB, and such blocks then go to the heap, where long-lived small blocks
pin them: the daemon's resident memory rose by about 20 MB over its first jobs (in-process, five
jobs: +19.8 MB by default, +4.0 MB with the threshold fixed)."""


def _fix_mmap_threshold() -> None:
    with contextlib.suppress(OSError, AttributeError):  # not glibc: its own allocator's defaults
        ctypes.CDLL(None).mallopt(-3, MMAP_THRESHOLD)  # M_MMAP_THRESHOLD


def run_daemon(cfg: CellConfig, stop: threading.Event | None = None, drives=None) -> int:
    """Run until `stop` is set or SIGTERM/SIGINT arrives; returns the exit status.

    drives: simulated drives already running in this process (`cellgate run --sim-drives`: the
    whole cell on a machine without CAN); their `stop()` is called after the gateway has closed.
    """
    stop = stop or threading.Event()
    _fix_mmap_threshold()
    memory = lock_memory() if cfg.gateway.rt_priority > 0 else "not locked (gateway.rt_priority = 0)"
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    gateway = Gateway(cfg)
    service = session = corrections = None
    try:
        log.info(
            "starting",
            extra={
                "fields": {
                    "cell_id": cfg.cell_id,
                    "cycle_ms": cfg.cycle_ms,
                    "record": str(gateway.record.path) if gateway.record else None,
                }
            },
        )
        # Zenoh first: opening a session starts its threads and sockets, a burst of work that must
        # not fall into the first cycles of the running loop.
        session = open_session(cfg, hub=True)
        gateway.session = session
        gateway.configure()
        # before enabling: the heartbeat the drives consume from here on must not wait behind the
        # machine's other work (a late one faults them, EMCY 0x8130), nor must simulated drives
        _helpers_realtime(cfg, gateway)
        gateway.activate()
        service = ZenohService(gateway, session)
        corrections = CorrectionWorker(gateway.corrector, session)
        _helpers_realtime(cfg, gateway)  # and the threads started since
        log.info(
            "ready",
            extra={
                "fields": {
                    "state": gateway.loop.state,
                    "scheduling": gateway.loop.scheduling,
                    "memory": memory,
                    "sync": gateway.sync_source,
                }
            },
        )
        while not stop.wait(0.5):
            pass
        log.info("stopping", extra={"fields": {"reason": "signal"}})
        return 0
    finally:
        if corrections is not None:
            corrections.close()
        if service is not None:
            service.close()
        gateway.close()
        if drives is not None:
            drives.stop()
        if session is not None:
            session.close()
        log.info("stopped", extra={"fields": {"t": time.time()}})
