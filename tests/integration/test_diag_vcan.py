"""The diagnostics subcommands on a real vcan0 (inside UML), with can-utils as the independent peer.

cansend puts frames on the bus that `cellgate candump` must decode live; can-utils' candump
records what the drives send and `cellgate candump --file` must decode it as it did live; a log
written by `cellgate record` is replayed by canplayer and decoded again. scan, sdo, nmt and drive
run against one `cellgate drives` process shared by the module (short timeouts: the whole file is
meant to stay well under 90 s inside UML). The subcommands run in this process (`main()`), one
at a time, so their stdout is the test's.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time

import pytest

from cellgate.main import main

from .harness import DrivesProcess

pytestmark = pytest.mark.vcan

BUS = ["--bus", "socketcan:vcan0"]
NODES = [1, 2, 3, 4, 5]
# frames no node answers: an SDO request to absent node 9, an EMCY and a TPDO of absent node 9
FOREIGN = [("609", "4000100000000000"), ("089", "1186110000000000"), ("189", "3716001000000000")]


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    proc = DrivesProcess([], log=tmp_path_factory.mktemp("drives") / "drives.err").start()
    yield proc
    proc.stop()


def cli_json(capsys, *argv) -> dict:
    assert main([*argv, *BUS, "--json"]) == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out)


def cansend(can_id: str, data: str) -> None:
    subprocess.run(["cansend", "vcan0", f"{can_id}#{data}"], check=True, timeout=10)


def while_running(argv: list[str], actions) -> int:
    """`main(argv)` (a live candump or a record) in this thread while `actions` run in another, then
    SIGINT stops it cleanly. The actions start once the subcommand has installed its SIGINT handler,
    which it does right after opening vcan0 (imports alone take seconds inside UML); a process start
    there takes 0.1 to 1 s, so no fixed window would fit the cansends. --seconds bounds a hung run."""
    default = signal.getsignal(signal.SIGINT)

    def act() -> None:
        deadline = time.monotonic() + 60
        while signal.getsignal(signal.SIGINT) is default and time.monotonic() < deadline:
            time.sleep(0.02)
        try:
            actions()
        finally:
            time.sleep(0.3)  # the last answers are in
            if signal.getsignal(signal.SIGINT) is not default:  # never interrupt pytest itself
                os.kill(os.getpid(), signal.SIGINT)

    sender = threading.Thread(target=act, daemon=True)
    sender.start()
    rc = main([*argv, *BUS, "--seconds", "60"])
    sender.join(10)
    return rc


def live_frames(capsys, actions) -> list[dict]:
    assert while_running(["candump", "--json"], actions) == 0
    return [json.loads(line) for line in capsys.readouterr().out.splitlines()]


def _content(frames: list[dict]) -> list[dict]:
    return [{k: v for k, v in f.items() if k not in ("t", "iface")} for f in frames]


def test_cansend_frames_are_decoded_live(drives, capsys):
    def send() -> None:
        cansend("000", "0203")  # NMT stop node 3
        cansend("000", "0103")  # NMT start node 3
        cansend("603", "4000100000000000")  # SDO upload of 0x1000 from node 3: the drive answers
        for can_id, data in FOREIGN:
            cansend(can_id, data)

    frames = live_frames(capsys, send)
    mine = [f for f in frames if f["id"] in (0x000, 0x603, 0x583, 0x609, 0x089, 0x189)]
    assert mine[:2] == [
        {**mine[0], "type": "NMT", "command": "stop", "target": 3},
        {**mine[1], "type": "NMT", "command": "start", "target": 3},
    ]
    request, response = (next(f for f in mine if f["id"] == i) for i in (0x603, 0x583))
    assert request["type"] == "SDO request" and request["object"] == "0x1000:00 Device type"
    assert response["service"] == "initiate upload" and response["value"] == 0x00020192
    emcy = next(f for f in mine if f["id"] == 0x089)
    assert (emcy["code"], emcy["meaning"], emcy["register"]) == ("0x8611", "following error", "0x11")
    tpdo = next(f for f in mine if f["id"] == 0x189)
    assert tpdo["fields"] == {"Statusword": 0x1637, "Position actual value": 4096}
    states = [f["state"] for f in frames if f["id"] == 0x703]
    assert "STOPPED" in states and states[-1] == "OPERATIONAL"  # the drive obeyed the NMT frames


def test_a_candump_log_decodes_from_the_file_as_it_did_live(drives, candump, capsys):
    dump = candump  # stopped here before its file is read, and by the fixture if the test fails first

    def send() -> None:
        for node in NODES:  # SDO traffic among the heartbeats: requests and the drives' answers
            cansend(f"6{node:02X}", "4041600000000000")

    frames = live_frames(capsys, send)
    time.sleep(0.2)
    dump.stop()
    assert main(["candump", "--file", str(dump.path), "--json"]) == 0
    from_file = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert sum(f["type"] == "SDO response" for f in frames) == 5
    # the file holds more (it ran longer): align on the first live frame, by content and time (the
    # kernel stamps a frame once for every socket that receives it)
    first, t0 = _content(frames)[0], frames[0]["t"]
    start = min(
        (i for i, f in enumerate(_content(from_file)) if f == first),
        key=lambda i: abs(from_file[i]["t"] - t0),
    )
    assert _content(from_file)[start : start + len(frames)] == _content(frames)
    assert [f["iface"] for f in from_file] == ["vcan0"] * len(from_file)


def test_a_cellgate_record_log_is_replayed_by_canplayer_and_decoded_again(drives, tmp_path, capsys):
    log = tmp_path / "recorded.log"
    assert while_running(["record", "--out", str(log)], lambda: [cansend(*frame) for frame in FOREIGN]) == 0
    capsys.readouterr()
    assert main(["candump", "--file", str(log), "--json"]) == 0
    recorded = [f for f in map(json.loads, capsys.readouterr().out.splitlines()) if f.get("node") == 9]
    assert [f["id"] for f in recorded] == [0x609, 0x089, 0x189]
    frames = live_frames(
        capsys, lambda: subprocess.run(["canplayer", "-I", str(log)], check=True, timeout=30)
    )
    replayed = [f for f in frames if f.get("node") == 9]
    assert _content(replayed) == _content(recorded)


def test_scan_finds_every_node_and_sdo_read_gives_the_cia402_device_type(drives, capsys):
    scan = cli_json(capsys, "scan", "--listen", "0.6", "--timeout", "2")
    assert [n["id"] for n in scan["nodes"]] == NODES
    assert all(
        n["device_type"] == 0x00020192 and n["name"] == "cellgate simulated servo" for n in scan["nodes"]
    )
    out = cli_json(capsys, "sdo", "read", "2", "0x1000", "--timeout", "2")
    assert (out["value"], out["meaning"]) == (0x00020192, "CiA 402 drive (servo drive)")


def test_nmt_stop_stops_a_node_and_start_brings_it_back(drives, candump, capsys):
    dump = candump
    stop = cli_json(capsys, "nmt", "stop", "2", "--timeout", "2")
    assert stop["nodes"][0]["state"] == "STOPPED"
    mark = time.monotonic()
    start = cli_json(capsys, "nmt", "start", "2", "--timeout", "2")
    assert start["nodes"][0]["state"] == "OPERATIONAL"
    time.sleep(max(0.0, 0.25 - (time.monotonic() - mark)))
    states = [f.data[0] for f in dump.frames() if f.can_id == 0x702]  # can-utils' view
    dump.stop()
    assert 0x04 in states and states[-1] == 0x05 and states.index(0x04) < len(states) - 1
    cli_json(capsys, "nmt", "preop", "all", "--timeout", "2")


def test_sdo_write_changes_an_object_that_a_read_shows(drives, capsys):
    before = cli_json(capsys, "sdo", "read", "B2", "0x6065", "--timeout", "2")["value"]
    assert main(["sdo", "write", "B2", "0x6065", str(before + 17), *BUS, "--timeout", "2"]) == 0
    capsys.readouterr()
    assert cli_json(capsys, "sdo", "read", "4", "0x6065", "--timeout", "2")["value"] == before + 17
    status = json.loads(drives.control("status 4"))  # the drive process itself
    assert status["node_id"] == 4
    out = cli_json(capsys, "drive", "B2", "--timeout", "2")
    assert out["state"] == "SWITCH ON DISABLED" and out["nmt"] == "PRE-OPERATIONAL"
