"""The run record: every cycle and every event of a daemon run, append-only, flushed regularly.

A record is a directory `<record_dir>/<UTC start time>/` holding

- `header.json`, written once at the start: format version, start time, cell_id, cycle_ms, axis
  names, counts_per_unit, the state names, the validated cell config (`config`, every key with its
  value, as `gateway.config.config_from_dict` reads it back) and the numpy dtype of a cycle row
  (`dtype`: names, formats, offsets and itemsize, which `numpy.dtype(header["dtype"])` takes as it is).
- `cycles.bin`: raw little-endian rows of CYCLE_DTYPE, one per cycle, appended. Read it with
  `numpy.fromfile(path, dtype=numpy.dtype(header["dtype"]))` (a partial last row after a crash is
  dropped), or with read_record().
- `events.jsonl`: one JSON object per line: `{"t": monotonic s, "wall": epoch s, "kind": .., ...}`
  (state changes, commands, faults with their cause, corrections, job start/end).

Cycle row fields (axis arrays in the order X, Y, B1, B2, C):
  t_s (loop clock, s from start), cycle, state (index into STATES), job_index (fractional plan
  sample, -1 without a job), pose (planned target pose in A: x, y, z mm, pitch, yaw deg),
  correction (active correction: dx, dy, dz mm, rx, ry, rz rotation vector deg), cmd (commanded
  counts), actual (actual counts from the TPDOs), ferr (following error, axis units),
  jitter_us (SYNC deviation from its ideal time), busy_us (the cycle's work time), held (1: a SYNC
  before this cycle's got no set-point: the drives bridged it on their last set-point velocity, or,
  without set-point extrapolation, the plan did not advance), sync (the SYNC number the cycle's
  targets were written for; the SYNCs it skips are the ones bridged).

The loop writes rows into a preallocated ring (no allocation, no I/O in the cycle); a writer thread
appends the new rows and the queued events and flushes every gateway.record_flush_s, so a crash
loses at most that much.
"""

from __future__ import annotations

import json
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from gateway.config import AXIS_NAMES, CellConfig
from gateway.states import STATES

FORMAT_VERSION = 3
"""2: the header holds the config and a dtype numpy takes as it is; cycle rows have `held`. 3: `sync`."""

CYCLE_DTYPE = np.dtype(
    [
        ("t_s", "<f8"),
        ("cycle", "<u8"),
        ("state", "u1"),
        ("job_index", "<f8"),
        ("pose", "<f8", (5,)),
        ("correction", "<f4", (6,)),
        ("cmd", "<i8", (5,)),
        ("actual", "<i8", (5,)),
        ("ferr", "<f8", (5,)),
        ("jitter_us", "<f4"),
        ("busy_us", "<f4"),
        ("held", "u1"),
        ("sync", "<u8"),
    ]
)


def dtype_to_json(dtype: np.dtype) -> dict:
    """A structured dtype as the JSON object numpy.dtype() takes back unchanged (names, formats, ...)."""
    formats = []
    for name in dtype.names:
        field = dtype.fields[name][0]
        base, shape = field.subdtype if field.subdtype is not None else (field, ())
        formats.append(f"{shape}{base.str}" if shape else base.str)
    return {
        "names": list(dtype.names),
        "formats": formats,
        "offsets": [dtype.fields[n][1] for n in dtype.names],
        "itemsize": dtype.itemsize,
    }


class RunRecord:
    """Writer of one run record (see the module docstring)."""

    def __init__(self, cfg: CellConfig, directory: Path | None = None, capacity: int = 1 << 15):
        root = Path(directory) if directory is not None else cfg.resolve(cfg.gateway.record_dir)
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")
        self.path = root / stamp
        self.path.mkdir(parents=True, exist_ok=False)
        header = {
            "format": FORMAT_VERSION,
            "started": stamp,
            "cell_id": cfg.cell_id,
            "cycle_ms": cfg.cycle_ms,
            "axes": list(AXIS_NAMES),
            "counts_per_unit": [cfg.axes[n].counts_per_unit for n in AXIS_NAMES],
            "states": list(STATES),
            "config": cfg.model_dump(mode="json"),
            "dtype": dtype_to_json(CYCLE_DTYPE),
        }
        (self.path / "header.json").write_text(json.dumps(header, indent=1) + "\n")
        self._cycles = open(self.path / "cycles.bin", "ab")  # noqa: SIM115 (closed in close())
        self._events = open(self.path / "events.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self.ring = np.zeros(capacity, dtype=CYCLE_DTYPE)
        self.written = 0
        """Rows handed over by the loop (ring index = written % capacity)."""
        self._flushed = 0
        self._queue: list[dict] = []
        self._lock = threading.Lock()
        self._flushing = threading.Lock()
        """Held through a whole flush: the writer thread's and a caller's flush (a test, close())
        would otherwise both write the rows since `_flushed`, and the file would hold them twice."""
        self._stop = threading.Event()
        self._flush_s = cfg.gateway.record_flush_s
        self._thread = threading.Thread(target=self._writer, name="record-writer", daemon=True)
        self._thread.start()

    # -- producer side ------------------------------------------------------------------------
    def row(self):
        """The next ring row to fill (the loop fills its fields, then calls commit())."""
        return self.ring[self.written % len(self.ring)]

    def commit(self) -> None:
        self.written += 1

    def event(self, kind: str, **fields) -> None:
        """Queue an event (any thread); it reaches the file at the next flush."""
        item = {"t": time.monotonic(), "wall": time.time(), "kind": kind, **fields}
        with self._lock:
            self._queue.append(item)

    # -- writer thread ------------------------------------------------------------------------
    def flush(self) -> None:
        with self._flushing:
            with self._lock:
                events, self._queue = self._queue, []
                end = self.written
            cap = len(self.ring)
            start = max(self._flushed, end - cap)  # rows overwritten before a flush are lost (counted)
            if start > self._flushed:
                events.append(
                    {
                        "t": time.monotonic(),
                        "wall": time.time(),
                        "kind": "record_overflow",
                        "lost_rows": start - self._flushed,
                    }
                )
            while start < end:
                i = start % cap
                j = min(cap, i + (end - start))
                self._cycles.write(self.ring[i:j].tobytes())
                start += j - i
            self._flushed = end
            for item in events:
                self._events.write(json.dumps(item, allow_nan=False, default=str) + "\n")
            self._cycles.flush()
            self._events.flush()

    def _writer(self) -> None:
        while not self._stop.wait(self._flush_s):
            self.flush()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.flush()
        self._cycles.close()
        self._events.close()


def read_record(path: str | Path) -> tuple[dict, np.ndarray, list[dict]]:
    """(header, cycle rows as a CYCLE_DTYPE array, events) of a run record directory."""
    path = Path(path)
    header = json.loads((path / "header.json").read_text())
    if header.get("format") != FORMAT_VERSION:
        raise ValueError(
            f"{path}: run record format {header.get('format')!r}, this reader knows {FORMAT_VERSION}"
        )
    dtype = np.dtype(header["dtype"])
    raw = (path / "cycles.bin").read_bytes()
    usable = len(raw) - len(raw) % dtype.itemsize
    rows = np.frombuffer(raw[:usable], dtype=dtype)
    events = []
    for line in (path / "events.jsonl").read_text(encoding="utf-8").splitlines():
        try:
            events.append(json.loads(line))
        except json.JSONDecodeError:
            break  # a line cut by a crash ends the readable part
    return header, rows, events


def latest_record(root: str | Path) -> Path:
    """The newest run record directory under `root`."""
    runs = sorted(p for p in Path(root).iterdir() if (p / "header.json").exists())
    if not runs:
        raise FileNotFoundError(f"no run record under {root}")
    return runs[-1]
