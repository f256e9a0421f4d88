"""Pure parts of the gateway: the local bus, bus budget, run record, playback ramps, request parsing,
candump decoding."""

from __future__ import annotations

import json
import math
import sys
import threading
import time
import tracemalloc
from types import SimpleNamespace

import can
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gateway.busload import BusLoadError, bus_load, check_bus_load, frame_bits
from gateway.canbus import LocalBus
from gateway.cia import NMT_OPERATIONAL
from gateway.config import AXIS_NAMES, load_config
from gateway.daemon.service import parse_request
from gateway.kinematics import PosePlatform
from gateway.master import AxisLink
from gateway.master.decode import Decoder, read_log
from gateway.master.layout import LAYOUTS
from gateway.messaging import MessageError
from gateway.record import CYCLE_DTYPE, RunRecord, read_record
from gateway.rt import motion
from gateway.rt.history import SyncHistory
from gateway.rt.motion import Playback, stop_cycles
from gateway.supervision import Supervisor
from gateway.trajectory import plan_joint_move


@given(
    st.integers(0, 0x7FF),
    st.binary(max_size=8),
    st.booleans(),
)
def test_the_local_bus_delivers_what_pythons_virtual_bus_delivers(can_id, data, own):
    """LocalBus (no deepcopy) and python-can's VirtualBus hand a receiver the same frame, and a
    sender that reuses its buffer afterwards (as canopen's PDO maps do) changes neither."""
    got = {}
    for kind in (LocalBus, can.interfaces.virtual.VirtualBus):
        channel = f"parts-{kind.__name__}"
        sender = kind(channel=channel, receive_own_messages=own, preserve_timestamps=True)
        receiver = can.interfaces.virtual.VirtualBus(channel=channel)
        try:
            buffer = bytearray(data)
            sender.send(can.Message(timestamp=12.5, arbitration_id=can_id, is_extended_id=False, data=buffer))
            buffer[:] = b"\xff" * len(buffer)
            frames = [receiver.recv(0.0), sender.recv(0.0)]
            got[kind] = [
                (m.arbitration_id, bytes(m.data), m.dlc, m.timestamp, m.is_rx) if m else None for m in frames
            ]
        finally:
            sender.shutdown()
            receiver.shutdown()
    assert got[LocalBus] == got[can.interfaces.virtual.VirtualBus]
    assert got[LocalBus][0] == (can_id, data, len(data), 12.5, True)
    assert (got[LocalBus][1] is not None) == own


def test_frame_bits_match_the_brief():
    assert frame_bits(0) == (47, 55)
    assert frame_bits(6) == (95, 115)
    assert frame_bits(8) == (111, 135)
    with pytest.raises(ValueError):
        frame_bits(9)


@given(st.integers(0, 8))
def test_stuffing_never_below_nominal(n):
    nominal, worst = frame_bits(n)
    assert nominal == 47 + 8 * n and worst == nominal + (34 + 8 * n - 1) // 4


def test_five_axes_at_2ms_fit_and_1ms_is_refused_with_the_arithmetic(cfg):
    load = check_bus_load(cfg)
    assert (load.nominal_bits, load.worst_bits) == (997, 1205)
    assert load.worst_share == pytest.approx(0.6025)
    with pytest.raises(BusLoadError) as err:
        check_bus_load(load_config(overrides={"cycle_ms": 1.0}))
    msg = str(err.value)
    assert "120.5%" in msg and "1205 bits" in msg and "cycle_ms must be >= 1.506" in msg and "lean" in msg
    # with the SYNC counter and both PDO counters (set-point extrapolation): a byte each more
    counted = load_config(overrides={"cycle_ms": 1.0, "gateway": {"setpoint_extrapolation_ms": 50.0}})
    with pytest.raises(BusLoadError) as err:
        check_bus_load(counted)
    msg = str(err.value)
    assert "131.5%" in msg and "1315 bits" in msg and "cycle_ms must be >= 1.644" in msg and "1.394 ms" in msg


def test_lean_layout_needs_less_bus_time():
    standard = bus_load(LAYOUTS["standard"], 5, 1.0, 1_000_000)
    lean = bus_load(LAYOUTS["lean"], 5, 1.0, 1_000_000)
    assert lean.worst_bits == 55 + 10 * 95 < standard.worst_bits
    assert lean.min_cycle_ms(0.8) == pytest.approx(1.25625)


def test_run_record_round_trip_and_crash_tolerance(cfg, tmp_path):
    rec = RunRecord(cfg, tmp_path)
    for k in range(10):
        row = rec.row()
        row["cycle"] = k
        row["cmd"] = [k, 2 * k, 0, 0, -k]
        rec.commit()
    rec.event("state", old="IDLE", new="RUNNING")
    rec.close()
    with open(rec.path / "cycles.bin", "ab") as f:
        f.write(b"\x01\x02\x03")  # a row cut short by a crash
    with open(rec.path / "events.jsonl", "a") as f:
        f.write('{"t": 1, "kind": "cut')
    header, rows, events = read_record(rec.path)
    assert header["axes"] == list(AXIS_NAMES) and rows.dtype == CYCLE_DTYPE
    assert rows["cycle"].tolist() == list(range(10)) and rows["cmd"][3].tolist() == [3, 6, 0, 0, -3]
    assert [e["kind"] for e in events] == ["state"]


@given(st.lists(st.integers(0, 12), max_size=40), st.integers(1, 10))
def test_a_sync_the_loop_wrote_nothing_for_holds_the_target_before_it(gaps, size):
    """Targets put before SYNCs with gaps between (SYNCs that went out while the loop was late):
    every SYNC the ring still covers reads the newest target put at or before it, and a SYNC after
    the newest put reads that one (the drives hold it)."""
    hist = SyncHistory(size, -1)
    put, n = {0: -1}, 0
    for k, gap in enumerate(gaps):
        n += gap
        hist.put(n, k)
        put[n] = k
    model = [put[max(m for m in put if m <= s)] for s in range(n + 4)]
    assert [hist.get(s) for s in range(max(0, n - size + 1), n + 4)] == model[max(0, n - size + 1) :]


@pytest.mark.parametrize(
    ("cycle_ms", "time_ms", "cycles_allowed"), [(8.0, 20.0, 2), (2.0, 20.0, 10), (8.0, 0.0, 0)]
)
def test_a_following_error_beyond_its_window_is_a_fault_once_it_lasts_the_time_out(
    cycle_ms, time_ms, cycles_allowed
):
    """gateway.following_error_time_ms, the gateway's 0x6066: beyond the window for up to the time-out
    (a drive's TPDOs a few SYNCs late inside UML read as 3 cycles of motion: X 2.07 mm against 2 mm
    for one cycle) is no fault; a cycle longer is, naming the axis; back inside, the count restarts."""
    cfg = load_config(overrides={"cycle_ms": cycle_ms, "gateway": {"following_error_time_ms": time_ms}})
    sup = Supervisor(cfg)
    links = [
        AxisLink(
            n, SimpleNamespace(id=k + 1), heartbeat_ns=time.monotonic_ns() + 10**12, nmt_state=NMT_OPERATIONAL
        )
        for k, n in enumerate(AXIS_NAMES)
    ]
    on = [True] * 5
    beyond = [0.0, 0.0, 1.5, 0.0, 0.0]  # B1 (window 1 mm) 1.5 mm behind
    inside = [0.0] * 5

    def check(ferr):
        return sup.check(links, on, ferr, 0, 0, False)

    for _ in range(2):  # twice: a spell inside the window in between starts the count again
        assert [check(beyond) for _ in range(cycles_allowed)] == [None] * cycles_allowed
        assert check(inside) is None
    for _ in range(cycles_allowed):
        check(beyond)
    fault = check(beyond)
    assert fault is not None and fault.kind == "following_error" and fault.axis == "B1", fault
    assert f"for {cycles_allowed + 1} cycles" in fault.message
    assert check(beyond) is not None
    on[2] = False  # a disabled axis is not supervised: its count restarts
    assert check(beyond) is None and sup.beyond[2] == 0


def test_flushes_from_several_threads_write_every_row_once(cfg, tmp_path):
    """The writer thread flushes on its own while a caller (a test, close()) flushes too: each row
    reaches the file once, in order. Unserialized, 20 000 rows came out as 27 200 with 142 seams
    where a flush wrote again rows another had written (issue 11's flaky straddle test: a seam
    inside the motion read as a 2.4 vmax step)."""
    switch = sys.getswitchinterval()
    sys.setswitchinterval(5e-5)  # the loop's spin sets this: threads switch often
    try:
        rec = RunRecord(cfg, tmp_path)
        n = 10_000

        def produce():
            for k in range(n):
                rec.row()["cycle"] = k
                rec.commit()
                if k % 50 == 0:
                    rec.flush()

        producer = threading.Thread(target=produce)
        producer.start()

        def flush_while_producing():
            while producer.is_alive():
                rec.flush()

        flushers = [threading.Thread(target=flush_while_producing) for _ in range(2)]
        for t in flushers:
            t.start()
        producer.join()
        for t in flushers:
            t.join()
        rec.close()
    finally:
        sys.setswitchinterval(switch)
    _, rows, _ = read_record(rec.path)
    assert rows["cycle"].tolist() == list(range(n))


def _plan(cfg, n=400):
    platform = PosePlatform.from_config(cfg)
    return plan_joint_move(platform, [0.0, 0.0, 0.0, 0.0, 0.0], [20.0, 5.0, 10.0, 8.0, 0.5], cfg.cycle_s), n


def test_pause_ramp_stops_on_the_path_without_a_step(cfg):
    plan, _ = _plan(cfg)
    pb = Playback(plan, cfg.cycle_s)
    for _ in range(len(plan.q) // 3):
        pb.advance()
    n = stop_cycles(pb.velocity(), [cfg.axes[a].amax for a in AXIS_NAMES], cfg.cycle_s, 0.0)
    pb.ramp_to(0.0, n)
    qs = [pb.advance()[0] for _ in range(n + 5)]
    assert pb.stopped and not pb.done
    dq = np.diff(np.array(qs), axis=0)
    vmax = np.array([cfg.axes[a].vmax for a in AXIS_NAMES]) * cfg.cycle_s
    assert (np.abs(dq) <= vmax + 1e-12).all()
    assert np.allclose(dq[-3:], 0.0)
    # the held point is on the plan between two of its samples
    i = int(pb.u)
    lo, hi = np.minimum(plan.q[i], plan.q[i + 1]), np.maximum(plan.q[i], plan.q[i + 1])
    assert ((qs[-1] >= lo - 1e-9) & (qs[-1] <= hi + 1e-9)).all()


def test_a_playback_streams_from_the_plans_arrays_without_a_python_object_per_sample(cfg):
    # the plan as lists of floats was 13 MB of small objects per job and replan (28 500 samples),
    # whose churn left the daemon's allocator fragmented: its memory grew from job to job
    plan, _ = _plan(cfg)
    tracemalloc.start()
    try:
        pb = Playback(plan, cfg.cycle_s)
        made = tracemalloc.take_snapshot().filter_traces([tracemalloc.Filter(True, motion.__file__)])
    finally:
        tracemalloc.stop()
    assert sum(t.size for t in made.traces) < plan.q.nbytes / 10
    u = len(plan.q) / 2.5
    q, pose = pb.sample(u)
    i, f = int(u), u - int(u)
    assert np.allclose(q, plan.q[i] + f * (plan.q[i + 1] - plan.q[i]))
    assert np.allclose(pose, plan.pose[i] + f * (plan.pose[i + 1] - plan.pose[i]))
    assert [type(v) for v in q + pose] == [float] * 10 and pb.sample(len(plan.q))[0] == plan.q[-1].tolist()


def test_joint_move_respects_axis_limits(cfg):
    plan, _ = _plan(cfg)
    v = np.abs(np.diff(plan.q, axis=0)) / cfg.cycle_s
    assert (v <= np.array([cfg.axes[a].vmax for a in AXIS_NAMES]) * 1.001).all()
    assert np.allclose(plan.q[-1], [20.0, 5.0, 10.0, 8.0, 0.5])


@pytest.mark.parametrize(
    ("verb", "payload", "message"),
    [
        ("move", b'{"pose": [1, 2, 3]}', "pose"),
        ("move", b'{"pose": [1, 2, 3, 4, NaN]}', "pose.4"),
        ("start", b'{"path": 5}', "path"),
        ("pause", b'{"force": true}', "force: unknown key"),
        ("pause", b"[1]", "must be a JSON object"),
        ("pause", b"\xff", "not JSON"),
    ],
)
def test_bad_requests_are_one_line_errors(verb, payload, message):
    with pytest.raises(MessageError, match=message) as err:
        parse_request(verb, payload)
    assert "\n" not in str(err.value)


def test_empty_payload_means_no_arguments():
    assert parse_request("pause", b"").stamp is None
    assert parse_request("move", b'{"pose": [1, 2, 3, 4, 5]}').pose == [1, 2, 3, 4, 5]


def test_candump_decodes_canopen_by_the_eds(cfg, tmp_path):
    log = tmp_path / "dump.log"
    log.write_text(
        "(1.000000) vcan0 000#8203\n(1.000100) vcan0 703#00\n(1.000200) vcan0 603#2F60600008000000\n"
        "(1.000300) vcan0 201#0F0000100000\n(1.000400) vcan0 080#\n(1.000500) vcan0 181#371600100000\n"
        "(1.000600) vcan0 083#1186110000000000\n(1.000700) vcan0 705#05\n"
    )
    dec = Decoder(cfg)
    out = [dec.decode(i, d) for _, _, i, d in read_log(str(log))]
    assert out[0] == {"type": "NMT", "command": "reset communication", "target": 3}
    assert out[1]["type"] == "boot-up" and out[1]["axis"] == "B1"
    assert out[2]["object"] == "0x6060:00 Modes of operation" and out[2]["value"] == 8
    assert out[3]["fields"] == {"Controlword": 15, "Target position": 4096}
    assert out[4] == {"type": "SYNC"}
    assert out[5]["fields"] == {"Statusword": 0x1637, "Position actual value": 4096}
    assert out[6]["code"] == "0x8611" and out[6]["meaning"] == "following error"
    assert out[7]["state"] == "OPERATIONAL" and out[7]["axis"] == "C"
    json.dumps(out)


def test_secure_config_loads_with_access_control():
    from gateway.messaging.session import zenoh_config

    cfg = load_config(load_config().base_dir / "cell-secure.yaml")
    assert cfg.zenoh.config_file == "zenoh-secure.json5"
    zenoh_config(cfg, hub=True)  # the JSON5 parses as a Zenoh config
    assert math.isclose(cfg.cycle_ms, 2.0)
