"""A run record as the plot and export subcommands read it: fields by name, optional ones tolerated.

The record (gateway.record) grows fields over time; everything here asks the cycle array's dtype
and the events for what they hold and uses only what is there. Cycle times (`t_s`, the loop's
clock) and event times (`t`, time.monotonic(); `wall`, epoch) are tied together by the state
changes, which appear in both: the cycle's `state` column and the `state` events.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from gateway.config import AXIS_NAMES

from .common import CliError

POSE_NAMES = ("x_mm", "y_mm", "z_mm", "pitch_deg", "yaw_deg")
CORRECTION_NAMES = ("dx_mm", "dy_mm", "dz_mm", "rx_deg", "ry_deg", "rz_deg")
COUNT_FIELDS = ("cmd", "actual")
"""Per-axis fields in encoder counts (the others, e.g. ferr, are in the axis's unit)."""


@dataclass
class Run:
    path: Path
    header: dict
    rows: np.ndarray
    events: list[dict]
    axes: tuple[str, ...] = field(init=False)
    cpu: np.ndarray = field(init=False)
    states: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        self.axes = tuple(self.header.get("axes") or AXIS_NAMES)
        cpu = self.header.get("counts_per_unit")
        self.cpu = np.asarray(cpu if cpu else [1.0] * len(self.axes), dtype=float)
        if self.header.get("states"):
            self.states = tuple(self.header["states"])
        else:
            from gateway.record import STATES

            self.states = tuple(STATES)

    def has(self, name: str) -> bool:
        return self.rows.dtype.names is not None and name in self.rows.dtype.names

    @property
    def t(self) -> np.ndarray:
        return self.rows["t_s"] if self.has("t_s") else np.arange(len(self.rows), dtype=float)

    def state_names(self) -> list[str]:
        if not self.has("state"):
            return []
        return [self.states[s] if s < len(self.states) else f"state {s}" for s in self.rows["state"]]

    def transitions(self) -> list[tuple[int, str]]:
        """(row index, new state) wherever the cycle's state changes, the first row included."""
        names = self.state_names()
        return [(i, s) for i, s in enumerate(names) if i == 0 or s != names[i - 1]]

    def loop_offset(self) -> float:
        """Event time `t` minus the cycles' `t_s` (0 if the record has no way to tell)."""
        changes = [(e["t"], e.get("new")) for e in self.events if e.get("kind") == "state" and "t" in e]
        for i, state in self.transitions()[1:]:  # the first change both record, e.g. IDLE -> RUNNING
            when = next((when for when, new in changes if new == state), None)
            if when is not None:
                return float(when - self.t[i])
        starts = [e["t"] for e in self.events if e.get("kind") == "loop_start" and "t" in e]
        return float(starts[0]) if starts else 0.0

    def event_t_s(self, event: dict, offset: float) -> float | None:
        return None if "t" not in event else float(event["t"]) - offset

    def wall_offset(self) -> float:
        """Epoch seconds minus event time `t` (from the events that carry both), else from the header."""
        pairs = [e["wall"] - e["t"] for e in self.events if "wall" in e and "t" in e]
        if pairs:
            return statistics.median(pairs)
        try:
            started = datetime.strptime(self.header["started"], "%Y%m%dT%H%M%S.%fZ").replace(tzinfo=UTC)
            return started.timestamp()
        except (KeyError, ValueError):
            return 0.0

    def axis_units(self, name: str) -> np.ndarray:
        """A per-axis field in the axis's unit (counts fields divided by counts_per_unit)."""
        values = np.asarray(self.rows[name], dtype=float)
        return values / self.cpu if name in COUNT_FIELDS else values

    def marks(self) -> dict[str, list[float]]:
        """Cycle times of the corrections taking effect, of the faults, and of held cycles (if recorded)."""
        t = self.t
        out: dict[str, list[float]] = {"correction": [], "fault": []}
        if self.has("correction") and len(self.rows) > 1:
            corr = np.asarray(self.rows["correction"], dtype=float).reshape(len(self.rows), -1)
            changed = np.flatnonzero(np.any(np.diff(corr, axis=0) != 0, axis=1)) + 1
            out["correction"] = [float(t[i]) for i in changed]
        else:
            offset = self.loop_offset()
            out["correction"] = [
                tt
                for e in self.events
                if e.get("kind") == "correction" and (tt := self.event_t_s(e, offset)) is not None
            ]
        out["fault"] = [float(t[i]) for i, s in self.transitions() if s == "FAULT"]
        if self.has("held"):  # cycles the loop held back (a late or stalled cycle): where each run starts
            held = np.asarray(self.rows["held"]).astype(bool)
            out["held"] = [float(t[i]) for i in np.flatnonzero(held & ~np.r_[False, held[:-1]])]
        return out


def load_run(path: str) -> Run:
    """The run record at `path`, or the newest one under it; CliError naming what is wrong."""
    from gateway.record import latest_record, read_record

    p = Path(path)
    if not p.is_dir():
        raise CliError(f"{path}: no such run record directory")
    if not (p / "header.json").exists():
        try:
            p = latest_record(p)
        except FileNotFoundError:
            raise CliError(f"{path}: not a run record (no header.json) and holds none") from None
    try:
        header, rows, events = read_record(p)
    except (ValueError, KeyError, OSError) as exc:  # JSONDecodeError is a ValueError
        raise CliError(f"{p}: unreadable run record: {exc}") from None
    if rows.dtype.names is None or "t_s" not in rows.dtype.names:
        raise CliError(f"{p}: run record without a t_s column")
    return Run(p, header, rows, events)
