"""Library parts of the diagnostics: frame logs in every format, exact frame bits, object meanings."""

from __future__ import annotations

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.busload import exact_frame_bits, frame_bits
from gateway.master.decode import (
    Decoder,
    device_type,
    emcy_meaning,
    log_line,
    read_log,
    sdo_abort_meaning,
    value_meaning,
)

frames = st.lists(
    st.tuples(
        st.floats(1e9, 2e9, allow_nan=False).map(lambda t: round(t, 6)),
        st.integers(0, 0x7FF),
        st.binary(max_size=8),
    ),
    max_size=20,
)


@settings(max_examples=50, deadline=None)
@given(frames)
def test_candump_lines_round_trip(tmp_path_factory, items):
    path = tmp_path_factory.mktemp("log") / "dump.log"
    path.write_text("".join(log_line(t, "vcan0", i, d) + "\n" for t, i, d in items))
    assert [(t, i, d) for t, _, i, d in read_log(path)] == [(t, i, d) for t, i, d in items]


def test_python_can_reads_what_record_writes_and_the_other_formats_read_back(tmp_path):
    msgs = [
        can.Message(timestamp=1797000000.5 + k / 100, arbitration_id=0x181 + k, data=bytes([k, 2, 3]))
        for k in range(4)
    ]
    log = tmp_path / "dump.log"
    log.write_text(
        "".join(log_line(m.timestamp, "vcan0", m.arbitration_id, bytes(m.data)) + "\n" for m in msgs)
    )
    back = list(can.CanutilsLogReader(str(log)))
    assert [(m.arbitration_id, bytes(m.data), m.channel) for m in back] == [
        (m.arbitration_id, bytes(m.data), "vcan0") for m in msgs
    ]
    for suffix in (".asc", ".blf", ".trc"):
        path = tmp_path / f"dump{suffix}"
        with can.Logger(str(path)) as writer:
            for m in msgs:
                writer(m)
        got = [(i, d) for _, _, i, d in read_log(path)]
        assert got == [(m.arbitration_id, bytes(m.data)) for m in msgs], suffix


@pytest.mark.parametrize(
    "line",
    [
        "(1.0) vcan0 181",
        "1.0 vcan0 181#00",
        "(x) vcan0 181#00",
        "(1.0) vcan0 18Z#00",
        "(1.0) vcan0 181#0",
        "junk",
    ],
)
def test_a_malformed_candump_line_names_file_and_line(tmp_path, line):
    path = tmp_path / "bad.log"
    path.write_text(f"(1.000000) vcan0 701#05\n{line}\n")
    with pytest.raises(ValueError, match=r"bad.log:2: not a candump -L line"):
        list(read_log(path))


def test_an_unreadable_binary_log_is_one_error(tmp_path):
    path = tmp_path / "bad.blf"
    path.write_bytes(b"not a blf file at all" * 4)
    with pytest.raises(ValueError, match=r"bad\.blf"):
        list(read_log(path))


def test_candump_log_with_direction_suffix_and_remote_frames(tmp_path):
    path = tmp_path / "dump.log"
    path.write_text("(1.000000) vcan0 701#05 R\n(1.000100) vcan0 702#R\n")
    assert [(i, d) for _, _, i, d in read_log(path)] == [(0x701, b"\x05"), (0x702, b"")]


@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_exact_frame_bits_lie_between_nominal_and_worst_case(can_id, data):
    nominal, worst = frame_bits(len(data))
    assert nominal <= exact_frame_bits(can_id, data) <= worst


def test_exact_frame_bits_count_the_stuff_bits():
    # SYNC: SOF + id 0x080 + RTR/IDE/r0 + DLC 0 = 0 0001 0000000 000 0000: 2 stuff bits before the CRC
    assert exact_frame_bits(0x080, b"") - frame_bits(0)[0] >= 2
    # alternating bits need no stuffing at all in the data field
    assert exact_frame_bits(0x555, b"\x55" * 8) < exact_frame_bits(0x000, b"\x00" * 8)
    with pytest.raises(ValueError):
        exact_frame_bits(0x800, b"")


def test_meanings_of_well_known_objects():
    assert device_type(0x00020192) == "CiA 402 drive (servo drive)"
    assert emcy_meaning(0x8611) == "following error" and emcy_meaning(0) == "error reset / no error"
    assert emcy_meaning(0x3210) == "Voltage"  # canopen's class table for codes not listed
    assert sdo_abort_meaning(0x06020000) == "Object does not exist"
    assert value_meaning(0x6041, 0, 0x0637) == "OPERATION ENABLED"
    assert value_meaning(0x6061, 0, 8) == "cyclic synchronous position"
    assert value_meaning(0x1003, 0, 2) is None and value_meaning(0x1003, 1, 0x8611) == "following error"


def test_decoder_names_an_sdo_abort(cfg):
    dec = Decoder(cfg)
    out = dec.decode(0x582, bytes.fromhex("8060600030000906"))
    assert out["object"] == "0x6060:00 Modes of operation"
    assert out["abort"] == "Code 0x06090030, Value range of parameter exceeded"
