"""The diagnostics subcommands against the real drive simulator on python-can's virtual bus.

The drives run in this process on a private virtual channel; each subcommand opens its own bus
object on it (`--bus virtual:CHANNEL`), as it would open socketcan:vcan0 beside other processes.
"""

from __future__ import annotations

import json
import threading
import time

import can
import pytest

from cellgate.main import main
from drives import DriveSet
from gateway.config import load_config
from gateway.master.decode import log_line, read_log

CHANNEL = "diag-unit"
BUS = ["--bus", f"virtual:{CHANNEL}"]
SUBCOMMANDS = ("scan", "sdo", "nmt", "drive", "record", "replay", "busload", "plot", "export", "candump")


@pytest.fixture(scope="module")
def drives():
    cfg = load_config(overrides={"can": {"channel": CHANNEL}})
    bus = can.Bus(interface="virtual", channel=CHANNEL)
    drives = DriveSet(cfg, bus).start()
    yield drives
    drives.stop()
    bus.shutdown()


def run_json(capsys, *argv) -> dict:
    assert main([*argv, *BUS, "--json"]) == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out)


def one_error_line(capsys, *argv) -> str:
    assert main(list(argv)) == 2
    err = capsys.readouterr().err.strip()
    assert err and "\n" not in err, err
    return err


def test_scan_finds_every_node_with_its_identity(drives, capsys):
    out = run_json(capsys, "scan", "--listen", "0.3")
    assert [n["id"] for n in out["nodes"]] == [1, 2, 3, 4, 5]
    for node, axis in zip(out["nodes"], ("X", "Y", "B1", "B2", "C")):
        assert node["axis"] == axis and node["device_type"] == 0x00020192
        assert node["name"] == "cellgate simulated servo" and node["serial"] == node["id"]
        assert node["state"] == "PRE-OPERATIONAL"


def test_sdo_read_gives_the_cia402_device_type_options_before_or_after(drives, capsys):
    after = run_json(capsys, "sdo", "read", "2", "0x1000")
    assert after == {
        "node": 2,
        "axis": "Y",
        "index": 0x1000,
        "sub": 0,
        "name": "Device type",
        "value": 0x00020192,
        "meaning": "CiA 402 drive (servo drive)",
    }
    assert main(["sdo", "--json", *BUS, "read", "Y", "1000"]) == 0
    assert json.loads(capsys.readouterr().out) == after


def test_sdo_write_in_axis_units_changes_what_a_read_shows(drives, capsys):
    cpu = drives["X"].axis.counts_per_unit
    assert main(["sdo", "write", "X", "0x6065", "0.25mm", *BUS]) == 0
    capsys.readouterr()
    out = run_json(capsys, "sdo", "read", "1", "0x6065")
    assert out["value"] == round(0.25 * cpu) and out["unit"] == "counts"
    assert out["axis_value"] == pytest.approx(0.25, abs=1 / cpu) and out["axis_unit"] == "mm"
    assert drives["X"].snapshot()  # the drive itself holds it:
    assert drives["X"].node.sdo[0x6065].raw == round(0.25 * cpu)
    assert main(["sdo", "write", "C", "0x607D:2", "12345", *BUS]) == 0
    capsys.readouterr()
    assert (
        run_json(capsys, "sdo", "read", "C", "607D:2")["name"] == "Software position limit.Max position limit"
    )


def test_sdo_abort_is_decoded_to_its_cia301_meaning(drives, capsys):
    err = one_error_line(capsys, "sdo", "write", "1", "0x6060", "3", *BUS)
    assert "SDO abort 0x06090030: Value range of parameter exceeded" in err


def test_nmt_stop_then_start_as_the_heartbeat_says(drives, capsys):
    out = run_json(capsys, "nmt", "stop", "2")
    assert out["nodes"] == [{"id": 2, "axis": "Y", "label": "node 2 (Y)", "state": "STOPPED"}]
    assert drives["Y"].nmt_state == "STOPPED"
    err = one_error_line(capsys, "sdo", "read", "2", "0x1000", "--timeout", "0.2", *BUS)
    assert "no SDO answer within 0.2 s (its heartbeat says STOPPED)" in err
    scan = run_json(capsys, "scan", "--listen", "0.3")
    assert {n["id"]: (n["state"], n["sdo"]) for n in scan["nodes"]}[2] == ("STOPPED", False)
    assert run_json(capsys, "nmt", "start", "Y")["nodes"][0]["state"] == "OPERATIONAL"
    assert drives["Y"].nmt_state == "OPERATIONAL"
    out = run_json(capsys, "nmt", "reset-comm", "all")  # boot-up, then pre-operational, every node
    assert [n["state"] for n in out["nodes"]] == ["PRE-OPERATIONAL"] * 5


def test_drive_shows_state_position_and_the_last_error_decoded(drives, capsys):
    assert drives.control("fault 5 0x8611").startswith("ok")
    out = run_json(capsys, "drive", "C")
    assert out["state"] == "FAULT" and out["error"] == {"code": "0x8611", "meaning": "following error"}
    assert out["mode_name"] == "cyclic synchronous position" and out["position"]["axis_unit"] == "deg"
    assert out["source"] == {"statusword": "sdo", "position": "sdo"} and out["nmt"] == "PRE-OPERATIONAL"
    assert main(["sdo", "write", "5", "0x6040", "0x80", *BUS]) == 0  # fault reset
    capsys.readouterr()
    out = run_json(capsys, "drive", "5")
    assert out["state"] == "SWITCH ON DISABLED" and out["error"]["code"] == "0x0000"
    assert out["last_error"] == {"code": "0x8611", "meaning": "following error"}  # 0x1003 keeps it
    assert main(["drive", "5", "--watch", "--count", "2", "--interval", "0.05", *BUS]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and all(line.startswith("node 5 (C) SWITCH ON DISABLED") for line in lines)


def test_record_then_replay_then_decode_again(drives, tmp_path, capsys):
    log = tmp_path / "rec.log"
    sender = can.Bus(interface="virtual", channel=CHANNEL)
    result = {}
    recorder = threading.Thread(
        target=lambda: result.update(rc=main(["record", "--out", str(log), "--seconds", "1.0", *BUS]))
    )
    recorder.start()
    time.sleep(0.3)
    sent = [
        (0x000, b"\x80\x00"),
        (0x603, bytes.fromhex("2F60600008000000")),
        (0x083, bytes.fromhex("1186110000000000")),
    ]
    for can_id, data in sent:
        sender.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
    recorder.join()
    assert result["rc"] == 0
    recorded = [(i, d) for _, iface, i, d in read_log(log) if iface == CHANNEL]
    assert all(f in recorded for f in sent)  # among the drives' heartbeats and SDO answers
    assert any(i == 0x701 for i, _ in recorded)
    # replayed: a listener sees the same frames in the same order, with their spacing
    listener = can.Bus(interface="virtual", channel=CHANNEL)
    t0 = time.monotonic()
    assert main(["replay", str(log), "--rate", "4", *BUS]) == 0
    took = time.monotonic() - t0
    got = []
    while (msg := listener.recv(0.05)) is not None:
        if msg.arbitration_id < 0x700 or msg.arbitration_id > 0x77F:  # the live heartbeats aside
            got.append((msg.arbitration_id, bytes(msg.data)))
    listener.shutdown()
    sender.shutdown()
    assert all(f in got for f in sent)
    spread = [t for t, *_ in read_log(log)]
    assert took >= (spread[-1] - spread[0]) / 4 - 0.05
    # and the recorded file decodes as CANopen
    capsys.readouterr()
    assert main(["candump", "--file", str(log), "--json"]) == 0
    decoded = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    kinds = {d["type"] for d in decoded}
    assert {"NMT", "SDO request", "EMCY", "heartbeat"} <= kinds


def test_busload_measures_the_cycle_beside_the_budget(drives, capsys):
    cfg = load_config()
    sync_bus = can.Bus(interface="virtual", channel=CHANNEL)
    task = sync_bus.send_periodic(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False), 0.01)
    try:
        out = run_json(capsys, "busload", "--measure", "0.6")
    finally:
        task.stop()
        sync_bus.shutdown()
    c, m = out["computed"], out["measured"]
    assert (c["nominal_bits"], c["worst_bits"], c["cycle_ms"]) == (997, 1205, cfg.cycle_ms)
    assert m["syncs"] >= 30 and m["cycle_ms"] == pytest.approx(10.0, rel=0.3)
    assert 0 < m["load"] < 0.05 and m["nominal_load"] <= m["load"]


def test_every_subcommand_has_help_with_an_example(capsys):
    for name in SUBCOMMANDS:
        with pytest.raises(SystemExit) as exc:
            main([name, "--help"])
        assert exc.value.code == 0
        text = capsys.readouterr().out
        assert "example:" in text and f"cellgate {name}" in text.split("example:")[1], name


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["sdo", "read", "9", "0x1000"], "unknown node '9'; the cell's nodes are 1 (X), 2 (Y)"),
        (["sdo", "read", "1", "0x1234"], "unknown object '0x1234': not in the drive EDS"),
        (["sdo", "read", "1", "0x607D"], "is a record; give a sub-index: 0x607D:0"),
        (["sdo", "read", "1", "0x607D:7"], "0x607D has no sub-index 7"),
        (["sdo", "write", "1", "0x6041", "3"], "Statusword is read-only"),
        (["sdo", "write", "1", "0x6065"], "sdo write takes NODE INDEX[:SUB] VALUE"),
        (["sdo", "read", "1", "0x6065", "5"], "sdo read takes no VALUE"),
        (["sdo", "write", "1", "0x6065", "five"], "not a value of its type: 'five'"),
        (["sdo", "write", "1", "0x6065", "-1"], "-1 is outside 0..4294967295"),
        (["sdo", "write", "5", "0x6065", "1mm"], "not a value of its type: '1mm'"),  # C is in deg
        (["nmt", "stop", "Q"], "unknown node 'Q'"),
        (["drive", "0"], "unknown node '0'"),
        (["drive", "1", "--watch", "--interval", "0"], "--interval must be > 0 s"),
        (["scan", "--listen", "0"], "--listen must be > 0 s"),
        (["record", "--out", "x.log", "--seconds", "-1"], "--seconds must be > 0"),
        (["record", "--out", "/no/such/dir/x.log", "--seconds", "0.1"], "No such file or directory"),
        (["replay", "/no/such.log"], "No such file or directory"),
        (["replay", "x.log", "--rate", "0"], "--rate must be > 0"),
        (["busload", "--measure", "-2"], "--measure must be > 0 s"),
        (["candump", "--seconds", "0"], "--seconds must be > 0"),
        (["candump", "--file", "/no/such.blf"], "/no/such.blf"),
        (["plot", "/no/such/run", "--out", "d"], "/no/such/run: no such run record directory"),
        (["export", "/no/such/run", "--mcap", "f.mcap"], "/no/such/run: no such run record directory"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, message, capsys):
    err = one_error_line(capsys, *argv, *BUS[: 2 if argv[0] not in ("plot", "export") else 0])
    assert message in err


def test_a_malformed_log_is_one_line_for_replay_and_candump(tmp_path, capsys):
    log = tmp_path / "bad.log"
    log.write_text(log_line(1.0, "vcan0", 0x701, b"\x05") + "\nnot a frame\n")
    for argv in (["replay", str(log), *BUS], ["candump", "--file", str(log)]):
        assert "bad.log:2: not a candump -L line: 'not a frame'" in one_error_line(capsys, *argv)


@pytest.mark.parametrize(
    "argv",
    [
        ["sdo", "frob", "1", "0x1000"],
        ["nmt", "halt", "1"],
        ["scan", "--bus", "vcan0"],
        ["record"],  # --out is required
        ["diagnose"],
    ],
)
def test_unknown_subcommands_and_malformed_options_are_usage_errors(argv):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
