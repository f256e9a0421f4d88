"""Property-based tests of every input from outside: Zenoh payloads, commands, the config, path and
calibration files, CAN frames. Each bad input is refused with one line (the input's own error type), counted
where a receiver counts, and never acted on; nothing else escapes (no other exception type)."""

from __future__ import annotations

import json
import math
import time
from types import SimpleNamespace

import can
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from gateway.config import AXIS_NAMES, DEFAULT_CONFIG, ConfigError, config_from_dict, load_config
from gateway.daemon.service import ZenohService
from gateway.messaging import MessageError, decode
from gateway.messaging.gateway import REQUESTS, VERBS, CommandReply, GatewayStatus
from gateway.messaging.laser import LaserNormal, LaserRaw
from gateway.messaging.vision import CameraFrame, VisionPose, decode_frame
from gateway.trajectory import PathError, parse_path
from gateway.trajectory.path import read_path
from tests.unit.test_fault_injection import wide
from tests.unit.test_gateway_loop import cell
from vision.laser.calibration import calibration_from_json, load_calibration

__all__ = ["cell"]  # the in-process cell fixture of test_gateway_loop

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
MODELS = [
    VisionPose,
    LaserRaw,
    LaserNormal,
    CameraFrame,
    GatewayStatus,
    CommandReply,
    *set(REQUESTS.values()),
]

scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
)
json_values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=12), inner, max_size=6),
    max_leaves=30,
)


def one_line(exc: BaseException) -> str:
    text = str(exc)
    assert text and "\n" not in text, repr(text)
    return text


# -- Zenoh payloads -----------------------------------------------------------------------------------
VALID = {
    VisionPose: {
        "stamp": 1.0,
        "seq": 1,
        "position_mm": [1.0, 2.0, 3.0],
        "rpy_deg": [None, 0.1, 0.2],
        "valid": True,
        "stage": "track",
    },
    LaserRaw: {"stamp": 1.0, "seq": 1, "readings_mm": [100.0, None, 101.0, 99.0]},
    LaserNormal: {
        "stamp": 1.0,
        "seq": 1,
        "normal": [0.0, 0.0, -1.0],
        "tilt_deg": 0.0,
        "residual_mm": 0.0,
        "valid": True,
        "reason": "ok",
        "method": "plane",
        "point_mm": [0.0, 0.0, 120.0],
    },
    CameraFrame: {"stamp": 1.0, "seq": 1, "width": 4, "height": 2, "encoding": "mono8"},
}


def payload_of(value) -> bytes:
    return json.dumps(value, allow_nan=True).encode()  # NaN and Infinity as a careless sender writes them


@FUZZ
@given(model=st.sampled_from(MODELS), raw=st.binary(max_size=200) | json_values.map(payload_of))
def test_any_payload_is_a_valid_message_or_one_line_refusal(model, raw):
    try:
        message = decode(model, raw)
    except MessageError as exc:
        assert one_line(exc).startswith(model.__name__)
        return
    dumped = json.dumps(message.model_dump(mode="json"), allow_nan=False)  # a decoded message is finite
    assert decode(model, dumped) == message


@FUZZ
@given(model=st.sampled_from(sorted(VALID, key=lambda m: m.__name__)), data=st.data())
def test_one_field_changed_is_a_valid_message_or_one_line_refusal(model, data):
    base = dict(VALID[model])
    key = data.draw(st.sampled_from(sorted(base)) | st.text(max_size=8))
    base[key] = data.draw(json_values)
    try:
        message = decode(model, payload_of(base))
    except MessageError as exc:
        one_line(exc)
        return
    json.dumps(message.model_dump(mode="json"), allow_nan=False)


@FUZZ
@given(payload=st.binary(max_size=64), meta=st.none() | json_values.map(payload_of) | st.binary(max_size=40))
def test_camera_frames(payload, meta):
    try:
        frame, img = decode_frame(payload, meta)
    except MessageError as exc:
        one_line(exc)
        return
    assert img.shape == (frame.height, frame.width) and img.dtype == np.uint8


# -- commands: the queryable ---------------------------------------------------------------------------
class _Query:
    def __init__(self, key: str, payload: bytes | None):
        self.key_expr = key
        self.payload = None if payload is None else SimpleNamespace(to_bytes=lambda: payload)
        self.replies: list[tuple[str, bytes]] = []

    def reply(self, key, payload) -> None:
        self.replies.append(("ok", payload))

    def reply_err(self, payload) -> None:
        self.replies.append(("err", payload))


@pytest.fixture
def service(cfg, monkeypatch):
    """A ZenohService on a stand-in session and gateway that records the commands it is asked to run."""
    monkeypatch.setattr(ZenohService, "_publish_status", lambda self: None)
    ran: list = []
    gw = SimpleNamespace(
        cfg=cfg, command=lambda verb, request: ran.append((verb, request)) or {"state": "IDLE"}
    )
    stub = SimpleNamespace(undeclare=lambda: None, put=lambda payload: None)
    session = SimpleNamespace(declare_queryable=lambda key, cb: stub, declare_publisher=lambda key: stub)
    svc = ZenohService(gw, session)
    yield svc, ran
    svc.close()


keys = st.sampled_from([f"cell/1/gateway/cmd/{v}" for v in VERBS]) | st.builds(
    lambda tail: f"cell/1/gateway/cmd/{tail}",
    st.sampled_from(["**", "*", "st$*", "start/x", "", "START"]) | st.text(max_size=10),
)


@FUZZ
@given(key=keys, raw=st.none() | st.binary(max_size=100) | json_values.map(payload_of))
def test_a_command_runs_only_on_its_exact_key_with_a_valid_request(service, key, raw):
    svc, ran = service
    ran.clear()
    query = _Query(key, raw)
    svc._on_query(query)  # a long command is answered from a thread of its own
    deadline = time.monotonic() + 5.0
    while not query.replies and time.monotonic() < deadline:
        time.sleep(0.001)
    time.sleep(0.01)  # and only once
    assert len(query.replies) == 1
    kind, answer = query.replies[0]
    reply = decode(CommandReply, answer)
    verb = key.rsplit("/", 1)[1]
    if ran:
        assert key == f"cell/1/gateway/cmd/{verb}" and verb in VERBS and kind == "ok" and reply.ok
        assert isinstance(ran[0][1], REQUESTS[verb])
    else:
        assert kind == "err" and not reply.ok
        assert reply.error and "\n" not in reply.error


# -- vision poses into the correction worker ----------------------------------------------------------
@pytest.fixture
def worker(correction_worker):
    return correction_worker


@FUZZ
@given(
    raw=st.binary(max_size=120)
    | json_values.map(payload_of)
    | st.builds(
        lambda d: {**VALID[VisionPose], **d},
        st.dictionaries(st.sampled_from(sorted(VALID[VisionPose])), json_values, max_size=2),
    ).map(payload_of)
)
def test_a_vision_pose_is_counted_invalid_or_taken(worker, raw):
    w, counts = worker
    before = dict(counts)
    sample = SimpleNamespace(
        payload=SimpleNamespace(to_bytes=lambda: raw),
        key_expr=f"fuzz/{time.monotonic_ns()}",
        source_info=None,
    )
    w._on_sample(sample)
    try:
        decode(VisionPose, raw)
    except MessageError:
        assert counts["invalid"] == before.get("invalid", 0) + 1
        return
    assert counts.get("invalid", 0) == before.get("invalid", 0)


# -- the config ------------------------------------------------------------------------------------------
RAW_CONFIG = yaml.safe_load(DEFAULT_CONFIG.read_text())
CONFIG_LINES = DEFAULT_CONFIG.read_text().splitlines()


def _paths(data):
    """Every (keys...) path to a leaf of a nested dict/list."""
    if isinstance(data, dict):
        for k, v in data.items():
            for rest in _paths(v):
                yield (k, *rest)
    elif isinstance(data, list):
        for i, v in enumerate(data):
            for rest in _paths(v):
                yield (i, *rest)
    yield ()


LEAVES = [p for p in _paths(RAW_CONFIG) if p]


@FUZZ
@given(where=st.sampled_from(LEAVES), value=json_values)
def test_any_config_value_loads_or_is_one_line_naming_the_key(where, value):
    data = json.loads(json.dumps(RAW_CONFIG))
    node = data
    for part in where[:-1]:
        node = node[part]
    node[where[-1]] = value
    try:
        config_from_dict(data, source=DEFAULT_CONFIG)
    except ConfigError as exc:
        assert one_line(exc).startswith(str(DEFAULT_CONFIG))


@FUZZ
@given(line=st.integers(0, len(CONFIG_LINES) - 1), text=st.text(max_size=30))
def test_any_config_line_edit_loads_or_is_one_line(tmp_path_factory, line, text):
    tmp = tmp_path_factory.mktemp("cfg")
    lines = list(CONFIG_LINES)
    head, sep, _ = lines[line].partition(":")
    lines[line] = f"{head}{sep} {text}" if sep else text
    (tmp / "cell.yaml").write_text("\n".join(lines) + "\n", encoding="utf-8")
    try:
        load_config(tmp / "cell.yaml")
    except ConfigError as exc:
        one_line(exc)


# -- path files ------------------------------------------------------------------------------------------
SECRET = "Q7Z"
cells = st.sampled_from(
    ["0", "1.5", "-2", "1e3", "nan", "inf", "", " ", SECRET, f"{SECRET}:x", '"a,b"', "1,2"]
) | st.text(alphabet="0123456789.,-e ", max_size=6)
rows = st.lists(st.lists(cells, min_size=0, max_size=4).map(",".join), max_size=6)
headers = st.sampled_from(
    ["x_mm,z_mm,alpha_deg", "alpha_deg,x_mm,z_mm", "x_mm,z_mm", f"x_mm,{SECRET},alpha_deg", SECRET, "# c"]
)


@FUZZ
@given(header=headers, body=rows)
def test_a_path_file_is_a_valid_path_or_one_line_without_its_content(header, body):
    try:
        path = parse_path("\n".join([header, *body]), "p.csv")
    except PathError as exc:
        assert SECRET not in one_line(exc) and one_line(exc).startswith("p.csv")
        return
    assert path.shape[1] == 3 and np.isfinite(path).all() and (np.diff(path[:, 0]) > 0).all()


@FUZZ
@given(raw=st.binary(max_size=200))
def test_a_path_file_of_any_bytes(tmp_path_factory, raw):
    file = tmp_path_factory.mktemp("path") / "p.csv"
    file.write_bytes(raw)
    try:
        read_path(file, name="p.csv")
    except PathError as exc:
        one_line(exc)


# -- laser calibration files -------------------------------------------------------------------------
GOOD_CAL = json.loads((DEFAULT_CONFIG.parent / "laser_cal.json").read_text())


numbers = st.floats(allow_nan=True, allow_infinity=True) | st.integers(-1000, 1000) | st.booleans()
vectors = st.lists(numbers, min_size=3, max_size=3)
sensors = st.lists(
    st.fixed_dictionaries({"origin_mm": vectors, "direction": vectors}), min_size=3, max_size=5
)
calibrations = (
    json_values
    | st.builds(
        lambda d: {**GOOD_CAL, **d},
        st.dictionaries(st.sampled_from(["sensors", "range_mm"]), json_values, max_size=2),
    )
    | st.builds(lambda r: {**GOOD_CAL, "range_mm": r}, st.lists(numbers, min_size=2, max_size=2))
    | st.builds(lambda s: {**GOOD_CAL, "sensors": s}, sensors)
)


@FUZZ
@given(obj=calibrations)
def test_a_calibration_is_usable_or_one_line(obj):
    try:
        cal = calibration_from_json(obj, source="cal.json")
    except ValueError as exc:
        assert one_line(exc).startswith("cal.json")
        return
    assert np.isfinite(cal.origins).all() and np.isfinite(cal.directions).all()
    near, far = cal.range_mm
    assert math.isfinite(near) and math.isfinite(far) and 0 <= near < far


@FUZZ
@given(raw=st.binary(max_size=120))
def test_a_calibration_file_of_any_bytes(tmp_path_factory, raw):
    file = tmp_path_factory.mktemp("cal") / "cal.json"
    file.write_bytes(raw)
    assume(raw.strip())
    with pytest.raises(ValueError) as exc:
        load_calibration(file)
    one_line(exc.value)


# -- CAN frames from a stranger on the bus --------------------------------------------------------------
TO_DRIVES = {0x000, 0x080, 0x100} | {
    base + n for base in (0x200, 0x300, 0x400, 0x500, 0x600) for n in range(128)
}
"""NMT, SYNC, TIME and every RPDO and SDO request: frames to the drives, which a stranger could use to
move them behind the gateway's back (a bus-level threat the gateway cannot see); not its input."""
node_frames = st.builds(
    lambda base, node: base + node,
    st.sampled_from([0x080, 0x180, 0x280, 0x380, 0x480, 0x580, 0x700]),
    st.integers(1, 5) | st.integers(6, 127),
)
can_ids = (node_frames | st.integers(1, 0x7FF)).filter(lambda i: i not in TO_DRIVES)


@pytest.fixture
def idle_gateway(cell):
    """(cfg, gateway) enabled and holding at idle, one for all the examples of a test."""
    cfg, _drives, gw = cell(**wide())
    return cfg, gw


def recover(gw) -> None:
    """reset until it takes (a reset refuses while a node's faked state has not been overwritten)."""
    deadline = time.monotonic() + 10.0
    while True:
        try:
            gw.reset()
            return
        except (RuntimeError, TimeoutError, ValueError):
            assert time.monotonic() < deadline, gw.loop.fault
            time.sleep(0.2)


@settings(FUZZ, max_examples=40)
@given(frames=st.lists(st.tuples(can_ids, st.binary(max_size=8)), min_size=1, max_size=12))
def test_any_frame_the_gateway_reads_moves_nothing(idle_gateway, frames):
    """Any frame the gateway reads (EMCY, TPDO, SDO reply, heartbeat and every other identifier no
    drive listens to), of any length, at idle: no exception leaves the cycle, the loop keeps its
    cycle, nothing non-finite is read as a position, and the targets stay within a following window
    of where they were; what it cannot take (a wrong TPDO, an EMCY, a heartbeat out of OPERATIONAL)
    is a fault with one line, and a reset recovers it."""
    cfg, gw = idle_gateway
    loop = gw.loop
    window = np.array([cfg.axes[n].following_error_window * cfg.axes[n].counts_per_unit for n in AXIS_NAMES])
    before, cycle = np.array(loop.cmd), loop.cycle
    with can.Bus(interface="virtual", channel=cfg.can.channel) as bus:
        for can_id, data in frames:
            bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
    time.sleep(0.1)
    assert loop.running and loop.cycle > cycle
    assert np.isfinite(loop.actual_q).all()
    assert (np.abs(np.array(loop.cmd) - before) <= window).all(), (loop.cmd, before)
    event(f"after the frames: {loop.state}")
    if loop.state == "FAULT":
        assert loop.fault.message and "\n" not in loop.fault.message
        recover(gw)
    assert loop.state == "IDLE"
