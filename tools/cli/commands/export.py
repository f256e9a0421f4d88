"""`cellgate export RUN --mcap FILE`: a run record as MCAP, for Foxglove and PlotJuggler.

Every message is JSON with a JSON schema (MCAP `jsonschema` schemas, `json` messages), so both
viewers show and plot every field without a plugin:

- `/cycles`: one message per cycle: t_s, cycle, state (name and index), job_index, pose
  {x_mm, y_mm, z_mm, pitch_deg, yaw_deg}, correction {dx_mm, .., rz_deg}, axes {X: {cmd, actual,
  ferr in the axis's unit, cmd_counts, actual_counts}, ...}, jitter_us, busy_us, and any other
  cycle field the record holds.
- `/events/<kind>`: the events by kind (state, correction, job_start, job_end, fault causes, and
  whatever kinds the record holds), each with its fields, `t_s` on the loop clock added.

The record's header is the MCAP metadata `cellgate.run`. Log times are epoch nanoseconds.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..common import CliError, add_json, emit, subcommand
from ..runs import CORRECTION_NAMES, COUNT_FIELDS, POSE_NAMES, Run, load_run

_JSON_TYPES = (
    (bool, "boolean"),
    (int, "integer"),
    (float, "number"),
    (str, "string"),
    (list, "array"),
    (dict, "object"),
)
_NAMED = {"pose": POSE_NAMES, "correction": CORRECTION_NAMES}
_NUMBER = ["number", "null"]  # null where the record holds NaN
_SCALAR_TYPES = {"t_s": "number", "cycle": "integer"}


def register(sub: argparse._SubParsersAction) -> None:
    p = subcommand(
        sub,
        "export",
        "export a run record as MCAP with JSON schemas (opens in Foxglove and PlotJuggler)",
        "cellgate export runs/20261216T063000.000000Z --mcap run.mcap",
    )
    p.add_argument("run", metavar="RUN", help="a run record directory (or one holding records: the newest)")
    p.add_argument("--mcap", required=True, type=Path, metavar="FILE", help="the MCAP file to write")
    add_json(p)
    p.set_defaults(func=run)


def _listify(values: np.ndarray) -> list:
    """Python lists of the column, NaN and infinity as None (JSON has no NaN: a pose outside a job)."""
    if values.dtype.kind != "f":
        return values.tolist()
    out = values.astype(object)
    out[~np.isfinite(values)] = None
    return out.tolist()


def _json_type(value) -> str | None:
    return next((name for kind, name in _JSON_TYPES if isinstance(value, kind)), None)


class CycleMessages:
    """The cycle rows as JSON-ready dicts, and their JSON schema, from the fields the record has."""

    def __init__(self, run: Run):
        self.run = run
        rows, n = run.rows, len(run.axes)
        self.scalars = [f for f in rows.dtype.names if rows.dtype[f].shape == () and f != "state"]
        self.named = {f: _NAMED[f] for f in _NAMED if run.has(f) and rows.dtype[f].shape == (len(_NAMED[f]),)}
        self.per_axis = [f for f in rows.dtype.names if f not in self.named and rows.dtype[f].shape == (n,)]
        self.others = [
            f for f in rows.dtype.names if rows.dtype[f].shape not in ((), (n,)) and f not in self.named
        ]
        self.states = run.state_names()
        # everything as Python lists once: much faster than per-element numpy access
        self.columns = {f: _listify(rows[f]) for f in rows.dtype.names if f != "state"}
        self.units = {f: _listify(run.axis_units(f)) for f in self.per_axis if f in COUNT_FIELDS}

    def schema(self) -> dict:
        props: dict = {
            f: {"type": _SCALAR_TYPES.get(f, "integer" if self.run.rows.dtype[f].kind in "iu" else _NUMBER)}
            for f in self.scalars
        }
        if self.states:
            props["state"] = {"type": "string", "enum": list(self.run.states)}
            props["state_index"] = {"type": "integer"}
        for f, names in self.named.items():
            props[f] = {"type": "object", "properties": {k: {"type": _NUMBER} for k in names}}
        axis_props: dict = {}
        for f in self.per_axis:
            axis_props[f] = {"type": _NUMBER}
            if f in self.units:
                axis_props[f"{f}_counts"] = {"type": "integer"}
        if axis_props:
            props["axes"] = {
                "type": "object",
                "properties": {a: {"type": "object", "properties": axis_props} for a in self.run.axes},
            }
        for f in self.others:
            props[f] = {"type": "array", "items": {"type": _NUMBER}}
        return {"title": "cellgate cycle", "type": "object", "properties": props}

    def message(self, i: int) -> dict:
        c = self.columns
        out: dict = {f: c[f][i] for f in self.scalars}
        if self.states:
            out["state"] = self.states[i]
            out["state_index"] = int(self.run.rows["state"][i])
        for f, names in self.named.items():
            out[f] = dict(zip(names, c[f][i]))
        if self.per_axis:
            axes: dict = {a: {} for a in self.run.axes}
            for f in self.per_axis:
                values = self.units[f][i] if f in self.units else c[f][i]
                for k, a in enumerate(self.run.axes):
                    axes[a][f] = values[k]
                    if f in self.units:
                        axes[a][f"{f}_counts"] = c[f][i][k]
            out["axes"] = axes
        for f in self.others:
            out[f] = list(np.ravel(np.asarray(c[f][i], dtype=object)))
        return out


def event_schema(kind: str, events: list[dict]) -> dict:
    props: dict = {}
    for e in events:
        for key, value in e.items():
            kind_of = _json_type(value)
            if kind_of and key not in props:
                props[key] = {"type": "number" if kind_of == "integer" and key in ("t", "wall") else kind_of}
    return {"title": f"cellgate event {kind}", "type": "object", "properties": props, "required": ["kind"]}


def write_mcap(run: Run, path: Path) -> dict:
    from mcap.writer import Writer

    offset, wall = run.loop_offset(), run.wall_offset()
    cycles = CycleMessages(run)
    by_kind: dict[str, list[dict]] = {}
    for e in run.events:
        t_s = run.event_t_s(e, offset)
        by_kind.setdefault(str(e.get("kind", "unknown")), []).append(
            {**e, **({"t_s": t_s} if t_s is not None else {})}
        )
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="", library="cellgate")
        writer.add_metadata("cellgate.run", {k: json.dumps(v) for k, v in run.header.items()})

        def channel(topic: str, schema: dict) -> int:
            sid = writer.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            return writer.register_channel(topic, "json", sid)

        messages: list[tuple[int, int, dict]] = []
        cid = channel("/cycles", cycles.schema())
        for i, t_s in enumerate(cycles.columns["t_s"]):
            messages.append((round((t_s + offset + wall) * 1e9), cid, i))
        for kind, events in sorted(by_kind.items()):
            eid = channel(f"/events/{kind}", event_schema(kind, events))
            for e in events:
                when = e["wall"] if "wall" in e else e.get("t", 0.0) + wall
                messages.append((round(when * 1e9), eid, e))
        messages.sort(key=lambda m: m[0])
        for seq, (ns, ch, item) in enumerate(messages):
            body = cycles.message(item) if ch == cid else item
            writer.add_message(ch, ns, json.dumps(body, default=str, allow_nan=False).encode(), ns, seq)
        writer.finish()
    return {"cycles": len(run.rows), "events": {k: len(v) for k, v in sorted(by_kind.items())}}


def run(args: argparse.Namespace) -> int:
    record = load_run(args.run)
    try:
        counts = write_mcap(record, args.mcap)
    except OSError as exc:
        raise CliError(f"--mcap {args.mcap}: {exc.strerror or exc}") from None
    out = {"run": str(record.path), "mcap": str(args.mcap), **counts}
    emit(out, args.json, _text)
    return 0


def _text(d: dict) -> str:
    events = ", ".join(f"{n} {kind}" for kind, n in d["events"].items()) or "none"
    return f"{d['mcap']}: {d['cycles']} cycles; events: {events}"
