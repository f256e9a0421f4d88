"""The diagnostics against a running gateway (the daemon's code, the drive simulator, virtual bus):
drive state from the PDOs, the measured bus load, and plot and export of the run record it wrote.

One gateway for the module: enabled, a short move, then a drive fault that the record shows. The
supervision limits are relaxed so a loaded test machine does not fake a fault of its own.
"""

from __future__ import annotations

import json
import time

import can
import matplotlib.image
import numpy as np
import pytest
from mcap.reader import make_reader

from cellgate.main import main
from drives import DriveSet
from gateway.config import AXIS_NAMES, load_config
from gateway.daemon import Gateway
from gateway.record import RunRecord, read_record
from gateway.rt.clock import MonotonicClock

CHANNEL = "diag-run"
BUS = ["--bus", f"virtual:{CHANNEL}"]


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    cfg = load_config(
        overrides={
            "can": {"channel": CHANNEL},
            "cycle_ms": 4.0,
            "gateway": {"record_dir": str(runs), "feedback_loss_cycles": 100, "overrun_limit": 100000},
            "drives": {"sync_loss_periods": 100},
        }
    )
    buses = [can.Bus(interface="virtual", channel=CHANNEL) for _ in range(2)]
    drives = DriveSet(cfg, buses[0]).start()
    gw = Gateway(cfg, bus=buses[1], clock=MonotonicClock(spin_ns=0), record_dir=runs)
    try:
        gw.configure()
        gw.activate()
        yield cfg, drives, gw
    finally:
        gw.close()
        drives.stop()
        for bus in buses:
            bus.shutdown()


def run_json(capsys, *argv) -> dict:
    assert main([*argv, "--json"]) == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out)


def test_drive_reads_state_and_position_from_the_pdos_while_the_gateway_runs(cell, capsys):
    _cfg, drives, _gw = cell
    out = run_json(capsys, "drive", "B1", *BUS)
    assert out["state"] == "OPERATION ENABLED" and out["nmt"] == "OPERATIONAL"
    assert out["source"] == {"statusword": "pdo", "position": "pdo"}
    assert abs(out["position"]["value"] - drives["B1"].position) <= 2


def test_busload_measures_the_gateways_cycle(cell, capsys):
    out = run_json(capsys, "busload", "--measure", "1.0", *BUS)
    computed, m = out["computed"], out["measured"]
    assert m["cycle_ms"] == pytest.approx(4.0, rel=0.25)  # the gateway's cycle, not the config file's
    assert m["syncs"] >= 100
    # SYNC, five RPDOs and five TPDOs in every cycle, now and then a heartbeat: between the budget's
    # nominal bits and its worst case plus the heartbeats (6 producers every 100 ms)
    assert computed["nominal_bits"] <= m["cycle_bits_mean"] <= computed["worst_bits"] + 6 * 65 * 4 / 100


@pytest.fixture(scope="module")
def record(cell):
    """The run record after a move and a drive fault."""
    _cfg, drives, gw = cell
    gw.move(np.asarray(gw.motion.current_pose()) + np.array([10.0, 3.0, 2.0, 0.1, 0.3]))
    gw.wait_idle(30.0)
    assert drives.control("fault 3 0x5441").startswith("ok")
    deadline = time.monotonic() + 5.0
    while gw.loop.state != "FAULT" and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.1)
    gw.record.flush()
    return gw.record.path


def test_plot_writes_readable_pngs_with_the_fault_marked(record, tmp_path, capsys):
    out = run_json(capsys, "plot", str(record.parent), "--out", str(tmp_path / "plots"))
    assert out["run"] == str(record) and out["faults"] == 1  # the newest record under the directory
    names = sorted(p.rsplit("/", 1)[1] for p in out["files"])
    assert names == ["axes.png", "path.png", "timing.png"]
    for path in out["files"]:
        image = matplotlib.image.imread(path)
        assert image.shape[0] > 300 and image.shape[1] > 600 and image.std() > 0.01  # not blank


def test_export_writes_an_mcap_with_every_channel_and_every_cycle(record, tmp_path, capsys):
    header, rows, events = read_record(record)
    path = tmp_path / "run.mcap"
    out = run_json(capsys, "export", str(record), "--mcap", str(path))
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counts = {c.topic: summary.statistics.channel_message_counts[i] for i, c in summary.channels.items()}
        kinds = {e["kind"] for e in events}
        assert set(counts) == {"/cycles"} | {f"/events/{k}" for k in kinds}
        assert counts["/cycles"] == out["cycles"] >= len(rows)  # flushed again since: at least as many
        for schema in summary.schemas.values():
            assert schema.encoding == "jsonschema" and json.loads(schema.data)["type"] == "object"
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        cycles = [json.loads(m.data) for _, ch, m in reader.iter_messages(topics=["/cycles"])]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert len(cycles) == counts["/cycles"]
    assert [c["cycle"] for c in cycles] == sorted(c["cycle"] for c in cycles)
    last = cycles[-1]
    assert last["state"] == "FAULT" and set(last["axes"]) == set(AXIS_NAMES)
    cpu = header["counts_per_unit"][0]
    assert last["axes"]["X"]["actual"] == pytest.approx(last["axes"]["X"]["actual_counts"] / cpu)
    assert json.loads(metadata["cellgate.run"]["axes"]) == list(AXIS_NAMES)


def _synthetic_record(cfg, directory, n=200):
    """A record with a correction taking effect at row 120, and an event kind the CLI never heard of."""
    rec = RunRecord(cfg, directory)
    for k in range(n):
        row = rec.row()
        row["t_s"], row["cycle"], row["state"] = k * 0.002, k, 3
        row["pose"] = [1500.0 + k * 0.01, 0.0, 900.0, 0.0, 0.0]
        row["correction"] = [0.5 if k >= 120 else 0.0, 0, 0, 0, 0, 0]
        row["cmd"] = row["actual"] = [k * 10] * 5
        row["jitter_us"], row["busy_us"] = 10.0 + k % 7, 100.0
        rec.commit()
    rec.event("vision_pose", position_mm=[1.0, 2.0, 3.0], valid=True, seq=7)
    rec.close()
    return rec.path


def test_plot_and_export_take_fields_they_do_not_know_and_mark_corrections(cfg, tmp_path, capsys):
    path = _synthetic_record(cfg, tmp_path / "runs")
    out = run_json(capsys, "plot", str(path), "--out", str(tmp_path / "plots"))
    assert out["corrections"] == 1 and out["faults"] == 0
    mcap = tmp_path / "run.mcap"
    out = run_json(capsys, "export", str(path), "--mcap", str(mcap))
    assert out["cycles"] == 200 and out["events"] == {"vision_pose": 1}
    with mcap.open("rb") as f:
        reader = make_reader(f)
        (schema, _, message), *_ = list(reader.iter_messages(topics=["/events/vision_pose"]))
    props = json.loads(schema.data)["properties"]
    assert props["position_mm"]["type"] == "array" and props["valid"]["type"] == "boolean"
    assert json.loads(message.data)["seq"] == 7


def test_cycle_messages_use_only_the_fields_a_record_has(cfg, tmp_path):
    from cellgate.commands.export import CycleMessages
    from cellgate.commands.plot import plot_axes
    from cellgate.runs import Run

    fields = [("t_s", "<f8"), ("state", "u1"), ("ferr", "<f8", (5,)), ("stall_ms", "<f4"), ("held", "u1")]
    slim = np.zeros(4, dtype=fields)
    slim["t_s"] = [0.0, 0.002, 0.004, 0.006]
    slim["ferr"][:, 4] = [np.nan, 0.5, 0.25, 0.0]
    slim["held"] = [0, 1, 1, 0]
    run = Run(tmp_path, {"axes": list(AXIS_NAMES)}, slim, [])
    messages = CycleMessages(run)
    assert set(messages.schema()["properties"]) == {"t_s", "stall_ms", "held", "state", "state_index", "axes"}
    first = messages.message(0)
    assert first["axes"]["C"]["ferr"] is None and first["state"] == "DISABLED"  # NaN is JSON null
    json.dumps(first, allow_nan=False)
    assert run.marks() == {"correction": [], "fault": [], "held": [0.002]}  # one held run, from its start
    plot_axes(run, tmp_path)
    assert (tmp_path / "axes.png").stat().st_size > 10_000


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        (lambda d: d.mkdir(), "not a run record (no header.json) and holds none"),
        (lambda d: (d.mkdir(), (d / "header.json").write_text("{")), "unreadable run record"),
        (lambda d: (d.mkdir(), (d / "header.json").write_text('{"format": 99}')), "format 99"),
    ],
)
def test_a_bad_run_record_is_one_line(tmp_path, capsys, setup, message):
    run = tmp_path / "run"
    setup(run)
    for argv in (["plot", str(run), "--out", str(tmp_path / "p")], ["export", str(run), "--mcap", "x.mcap"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err


def test_an_unwritable_mcap_is_one_line(cfg, tmp_path, capsys):
    path = _synthetic_record(cfg, tmp_path / "runs", n=3)
    assert main(["export", str(path), "--mcap", str(tmp_path / "no" / "such" / "x.mcap")]) == 2
    assert "No such file or directory" in capsys.readouterr().err
