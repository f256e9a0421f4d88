"""All simulated drives of a cell on one bus connection, with their clock and runtime control."""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can
import canopen

from gateway.config import AXIS_NAMES, PROJECT_CONFIG_DIR, CellConfig

from .drive import FOREVER, FrameClock, SimDrive

SYNCED_WAKE_PERIODS = 4
"""While SYNCs come the watchdogs run every this many periods (a master heartbeat judged up to that
late; loss of SYNC is judged at the resolution once 10 periods went without one)."""


def eds_path(cfg: CellConfig) -> Path:
    """The drive EDS: `drives.eds` relative to the config file, else the project's config/ copy."""
    path = cfg.resolve(cfg.drives.eds)
    if not path.exists() and not Path(cfg.drives.eds).is_absolute():
        path = PROJECT_CONFIG_DIR / cfg.drives.eds
    if not path.exists():
        raise ValueError(f"drives.eds: no such EDS file: {path}")
    return path


class DriveSet:
    """The cell's simulated drives, one per configured axis, sharing one bus connection.

    `bus` is a python-can bus (each process or in-process user needs its own bus object on the
    virtual interface, since a bus does not receive its own frames), or a function that opens one
    at start(), e.g. `lambda: gateway.canbus.open_bus(cfg.can)`; such a bus is shut down at stop().

    >>> drives = DriveSet(cfg, can.Bus(interface="virtual", channel="cellgate"))
    >>> drives.start(); drives["X"].state; drives.stop()
    """

    def __init__(self, cfg: CellConfig, bus: can.BusABC | Callable[[], can.BusABC]):
        self.cfg = cfg
        eds = eds_path(cfg)
        self._open_bus = None if isinstance(bus, can.BusABC) else bus
        self.bus = bus if self._open_bus is None else None
        clock = FrameClock()
        self.drives = {
            name: SimDrive(name, axis, cfg.drives, cfg.cycle_s, eds, clock) for name, axis in cfg.axes.items()
        }
        self.network: canopen.Network | None = None
        self._stop = threading.Event()
        self._clock: threading.Thread | None = None

    def __getitem__(self, key: str | int) -> SimDrive:
        """A drive by axis name ("X") or node id (1)."""
        if isinstance(key, int) or (isinstance(key, str) and key.isdigit()):
            nid = int(key)
            for drive in self.drives.values():
                if drive.node.id == nid:
                    return drive
            raise KeyError(f"no drive with node id {nid}")
        if key not in self.drives:
            raise KeyError(f"unknown axis {key!r}; axes are {', '.join(AXIS_NAMES)}")
        return self.drives[key]

    def __iter__(self):
        return iter(self.drives.values())

    def start(self, clock: bool = True) -> DriveSet:
        """Connect, boot every node (boot-up message, heartbeat) and start the drives' clock.

        clock False: no wall-clock watchdogs and free-running ticks between SYNCs, for simulated
        time, where a SYNC may come a wall-clock second late and every drive ticks on SYNC alone.
        """
        if self._open_bus is not None:
            self.bus = self._open_bus()
        self.network = canopen.Network(self.bus)
        self.network.NOTIFIER_CYCLE = 0.1  # the receive thread notices stop() within 0.1 s
        self.network.connect()
        for drive in self:
            drive.attach(self.network)
        for drive in self:
            drive.boot()
        self._stop.clear()
        if clock:
            self._clock = threading.Thread(target=self._run_clock, name="drives-clock", daemon=True)
            self._clock.start()
        return self

    def take_reception(self) -> None:
        """From now on frames reach the drives only through `pump()`, in the caller's thread (no
        receive thread): simulated time answers every SYNC in the loop's own thread, without a
        hand-over between threads for each frame."""
        if self.network.notifier is not None:
            self.network.notifier.stop(self.network.NOTIFIER_SHUTDOWN_TIMEOUT)
            self.network.notifier = None

    def pump(self) -> None:
        """Dispatch every frame the drives' bus holds, now (after take_reception)."""
        bus, listeners = self.bus, self.network.listeners
        while (msg := bus.recv(0.0)) is not None:
            for listener in listeners:
                listener.on_message_received(msg)

    def stop(self) -> None:
        """Stop the clock and every producer, and release the bus (shut down only if opened here)."""
        self._stop.set()
        if self._clock is not None:
            self._clock.join(timeout=2.0)
        if self.network is not None and self.network.notifier is not None:
            # first the receive thread: a SYNC handled after detach() would send on no network
            self.network.notifier.stop(self.network.NOTIFIER_SHUTDOWN_TIMEOUT)
        for drive in self:
            drive.detach()
        if self.network is not None:
            if self._open_bus is not None:
                self.bus.shutdown()
                self.bus = None
            self.network = None

    def __enter__(self) -> DriveSet:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run_clock(self) -> None:
        """Between SYNCs: watchdogs (loss of SYNC, master heartbeat) and the drives' free-running ticks.

        It wakes every `resolution` s or a little later: while SYNCs come, every
        SYNCED_WAKE_PERIODS periods, half a SYNC period after one, never with one (the SYNCs then
        run the drives, so only the watchdogs are left; inside UML each wake-up is several system
        calls of about 90 us). A watchdog wake-up that coincided with the SYNC every few cycles delayed
        a real-time master's SYNC on the shared CPUs (tools/bench/rt_loop.py: 1 cycle in 5 late by
        50-300 us).

        A real drive's watchdogs run on its own hardware. When this simulator's process (or the PC)
        stalls, the SYNCs and heartbeats of that time wait in the socket, unread: a wake-up that
        comes that late excuses the stall (SimDrive.excuse) before the watchdogs judge.
        """
        drives = list(self)
        resolution = max(self.cfg.cycle_s, 0.005)
        while True:
            now = time.monotonic()
            wake = now + resolution
            last = max(drive.last_sync for drive in drives)
            period = drives[0].sync_period
            if now - last < 10 * period:  # SYNCs are coming: wake mid-cycle, every few of them
                wake = now + SYNCED_WAKE_PERIODS * period
                wake = last + (math.ceil((wake - last) / period - 0.5) + 0.5) * period
            if self._stop.wait(wake - now):
                return
            now = time.monotonic()
            stalled = now - wake - 2 * resolution
            for drive in drives:
                if stalled > 0:  # this process or the machine stood still, not the bus: see excuse()
                    drive.excuse(stalled)
                drive.poll(now)

    def status(self) -> list[dict]:
        return [drive.snapshot() for drive in self]

    def control(self, line: str) -> str:
        """One runtime-control command (docs/canopen.md, "cellgate drives"); returns the one-line reply.

        silence NODE on|off · delay NODE MS · drop NODE N|all|off · fault NODE CODE · status [NODE]
        NODE is a node id or an axis name. Each command is also reachable over SDO on 0x2000.
        """
        words = line.split()
        if not words:
            return ""
        try:
            if words[0].lower() == "status":
                return json.dumps(self[words[1]].snapshot() if len(words) > 1 else self.status())
            drive, sub, value = self.parse(line)
            drive.write(0x2000, sub, value)
        except (KeyError, ValueError, IndexError) as exc:
            return f"error: {exc.args[0] if exc.args else exc}"
        except canopen.sdo.SdoAbortedError as exc:
            return f"error: refused by node: {exc}"
        return f"ok {line.strip()}"

    def parse(self, line: str) -> tuple[SimDrive, int, int]:
        """A fault-injection command as (drive, 0x2000 sub-index, value); ValueError/KeyError if bad."""
        words = line.split()
        if len(words) != 3 or words[0].lower() not in _COMMANDS:
            raise ValueError(
                f"unknown command {line.strip()!r}; use {'/'.join(_COMMANDS)} NODE VALUE or status [NODE]"
            )
        sub, value = _COMMANDS[words[0].lower()](words[2])
        return self[words[1]], sub, value


def _on_off(text: str) -> tuple[int, int]:
    if text.lower() not in ("on", "off", "1", "0"):
        raise ValueError(f"silence takes on or off, not {text!r}")
    return 1, int(text.lower() in ("on", "1"))


def _delay(text: str) -> tuple[int, int]:
    ms = int(text)
    if not 0 <= ms <= 65535:
        raise ValueError(f"delay must be 0..65535 ms, not {ms}")
    return 2, ms


def _drop(text: str) -> tuple[int, int]:
    n = {"all": FOREVER, "off": 0}.get(text.lower())
    if n is None:
        n = int(text)
        if not 0 <= n < FOREVER:
            raise ValueError(f"drop takes a count 0..{FOREVER - 1}, all or off, not {text!r}")
    return 3, n


def _fault(text: str) -> tuple[int, int]:
    code = int(text, 0)
    if not 0 < code <= 0xFFFF:
        raise ValueError(f"fault code must be 0x0001..0xFFFF, not {text!r}")
    return 4, code


_COMMANDS = {"silence": _on_off, "delay": _delay, "drop": _drop, "fault": _fault}
