"""CANopen meaning of CAN frames and of object values, and CAN frames from log files.

`Decoder(cfg).decode(can_id, data)` names what a frame is, by the drive EDS and the node ids of the
config: NMT commands, SYNC, EMCY with the error code's meaning, heartbeat and boot-up with the NMT
state, PDOs field by field (the gateway's configured PDO layout, else the EDS default mapping), SDO
requests and responses with the object's name and abort codes' CiA 301 meaning.

`read_log(path)` yields the frames of a `candump -L` log (the default; a malformed line is an error
naming the file and the line) or of any other log format python-can reads (.asc, .blf, .trc, .csv,
by suffix). `log_line` writes one frame as a `candump -L` line, which can-utils' canplayer and
python-can's CanutilsLogReader read back.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path

from canopen.emcy import EmcyError
from canopen.sdo.exceptions import SdoAbortedError

NMT_COMMANDS = {
    0x01: "start",
    0x02: "stop",
    0x80: "enter pre-operational",
    0x81: "reset node",
    0x82: "reset communication",
}
NMT_STATES = {0x00: "boot-up", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}
# Specific CiA 301/402 error codes; canopen's table only knows the classes (e.g. "Monitoring").
EMCY_CODES = {
    0x8110: "CAN overrun",
    0x8120: "CAN error passive",
    0x8130: "life guard / heartbeat error",
    0x8140: "recovered from bus off",
    0x8210: "PDO not processed (length error)",
    0x8400: "velocity speed controller",
    0x8500: "position controller",
    0x8611: "following error",
    0x8612: "reference limit",
    0x8700: "sync controller (SYNC lost)",
    0x5441: "device-specific (injected fault)",
    0x6320: "parameter error",
}
MODES = {1: "profile position", 8: "cyclic synchronous position"}
# CiA 301 device type (0x1000): the low word is the device profile number.
PROFILES = {401: "CiA 401 generic I/O", 402: "CiA 402 drive", 406: "CiA 406 encoder"}
_CIA402_TYPES = {0x0002: "servo drive", 0x0001: "frequency converter", 0x0003: "stepper motor"}
_SDO_CLIENT = {
    0: "download segment",
    1: "initiate download",
    2: "initiate upload",
    3: "upload segment",
    4: "abort",
    5: "block upload",
    6: "block download",
}
_SDO_SERVER = {
    0: "upload segment",
    1: "download segment",
    2: "initiate upload",
    3: "initiate download",
    4: "abort",
    5: "block download",
    6: "block upload",
}
# python-can readers by suffix; any other file is read as a candump -L log.
PYTHON_CAN_FORMATS = (".asc", ".blf", ".trc", ".csv", ".mf4")


def emcy_meaning(code: int) -> str:
    """The CiA 301/402 meaning of an error code (EMCY, 0x603F, 0x1003)."""
    if code & 0xFF00 == 0:
        return "error reset / no error"
    return EMCY_CODES.get(code) or EmcyError(code, 0, b"", 0).get_desc() or "unknown error code"


def device_type(value: int) -> str:
    """What a 0x1000 device type says, e.g. 'CiA 402 drive (servo drive)'."""
    profile, extra = value & 0xFFFF, value >> 16
    name = PROFILES.get(profile, f"CiA {profile}" if profile else "no standard profile")
    if profile == 402 and (extra & 0xFF) in _CIA402_TYPES:
        name += f" ({_CIA402_TYPES[extra & 0xFF]})"
    return name


def sdo_abort_meaning(code: int) -> str:
    """CiA 301 meaning of an SDO abort code."""
    return SdoAbortedError.CODES.get(code, "unknown abort code")


class Decoder:
    """CANopen meaning of frames, from the drive EDS and the node ids of the config."""

    def __init__(self, cfg, layout: str = "config"):
        import canopen

        from .layout import layout_of

        self.od = canopen.import_od(str(cfg.resolve(cfg.drives.eds)))
        self.axes = {cfg.axes[n].node_id: n for n in cfg.axes}
        self.pdo_maps: dict[tuple[str, int], list[tuple[int, int, int]]] = {}
        for kind, base in (("RPDO", 0x1600), ("TPDO", 0x1A00)):
            for number in range(1, 5):
                self.pdo_maps[(kind, number)] = self._eds_map(base + number - 1)
        if layout == "config":
            spec = layout_of(cfg)
            for kind, specs in (("RPDO", spec.rpdos), ("TPDO", spec.tpdos)):
                for number in range(1, 5):
                    self.pdo_maps[(kind, number)] = []
                for s in specs:
                    self.pdo_maps[(kind, s.number)] = list(s.objects)

    def _eds_map(self, index: int) -> list[tuple[int, int, int]]:
        record = self.od.get(index)
        if record is None:
            return []
        count = record[0].default or 0
        out = []
        for sub in range(1, count + 1):
            value = record[sub].default or 0
            out.append((value >> 16, (value >> 8) & 0xFF, value & 0xFF))
        return out

    def _name(self, index: int, subindex: int) -> str:
        try:
            obj = self.od[index]
            var = obj if not hasattr(obj, "subindices") else obj[subindex]
            base = obj.name if var is obj else f"{obj.name}.{var.name}"
            return f"0x{index:04X}:{subindex:02X} {base}"
        except KeyError:
            return f"0x{index:04X}:{subindex:02X}"

    def _value(self, index: int, subindex: int, raw: bytes):
        try:
            obj = self.od[index]
            var = obj if not hasattr(obj, "subindices") else obj[subindex]
            return var.decode_raw(raw)
        except (KeyError, struct.error, ValueError):
            return raw.hex()

    def decode(self, can_id: int, data: bytes) -> dict:
        func, node = can_id & 0x780, can_id & 0x7F
        who = {"node": node, "axis": self.axes.get(node)} if node else {}
        if can_id == 0x000 and len(data) >= 2:
            target = data[1] or "all"
            return {"type": "NMT", "command": NMT_COMMANDS.get(data[0], f"0x{data[0]:02X}"), "target": target}
        if can_id == 0x080:
            return {"type": "SYNC", **({"counter": data[0]} if data else {})}
        if func == 0x080 and node and len(data) >= 3:
            code, register = struct.unpack_from("<HB", data)
            return {
                "type": "EMCY",
                **who,
                "code": f"0x{code:04X}",
                "meaning": emcy_meaning(code),
                "register": f"0x{register:02X}",
            }
        if func == 0x700 and data:
            state = data[0] & 0x7F
            return {
                "type": "boot-up" if state == 0 else "heartbeat",
                **who,
                "state": NMT_STATES.get(state, f"0x{state:02X}"),
            }
        if 0x180 <= func <= 0x500:
            kind = "TPDO" if func in (0x180, 0x280, 0x380, 0x480) else "RPDO"
            number = (func - (0x180 if kind == "TPDO" else 0x200)) // 0x100 + 1
            fields, bit = {}, 0
            for index, subindex, bits in self.pdo_maps[(kind, number)]:
                nbytes = bits // 8
                if bit // 8 + nbytes > len(data):
                    break
                name = self.od[index].name if index in self.od else f"0x{index:04X}"
                fields[name] = self._value(index, subindex, bytes(data[bit // 8 : bit // 8 + nbytes]))
                bit += bits
            return {"type": f"{kind}{number}", **who, "fields": fields or data.hex()}
        if func in (0x580, 0x600) and len(data) >= 4:
            return self._sdo("response" if func == 0x580 else "request", who, data)
        return {"type": "unknown", "data": data.hex()}

    def _sdo(self, direction: str, who: dict, data: bytes) -> dict:
        cs = data[0] >> 5
        names = _SDO_SERVER if direction == "response" else _SDO_CLIENT
        out = {"type": f"SDO {direction}", **who, "service": names.get(cs, f"cs {cs}")}
        segment = cs in (0, 3) if direction == "request" else cs in (0, 1)
        if segment:
            return out  # segments carry no index
        index, subindex = struct.unpack_from("<HB", data, 1)
        out["object"] = self._name(index, subindex)
        if cs == 4:
            out["abort"] = str(SdoAbortedError(struct.unpack_from("<I", data, 4)[0]))
        elif data[0] & 0x02:  # expedited: the value is in the frame
            size = 4 - ((data[0] >> 2) & 0x3) if data[0] & 0x01 else 4
            out["value"] = self._value(index, subindex, bytes(data[4 : 4 + size]))
        return out


def read_log(path: str | Path) -> Iterator[tuple[float, str, int, bytes]]:
    """(time, interface, CAN id, data) of each frame of a log file; ValueError naming a bad line."""
    path = Path(path)
    if path.suffix.lower() in PYTHON_CAN_FORMATS:
        yield from _python_can_log(path)
        return
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, start=1):
            parts = line.split()
            if not parts:
                continue
            try:
                if len(parts) not in (3, 4) or (len(parts) == 4 and parts[3] not in ("R", "T")):
                    raise ValueError
                stamp, ident, (_, sep, data) = parts[0], parts[2], parts[2].partition("#")
                if not (stamp.startswith("(") and stamp.endswith(")") and sep):
                    raise ValueError
                if data.startswith("R"):
                    data = ""
                yield float(stamp[1:-1]), parts[1], int(ident.partition("#")[0], 16), bytes.fromhex(data)
            except ValueError:
                raise ValueError(f"{path}:{n}: not a candump -L line: {line.strip()!r}") from None


def _python_can_log(path: Path) -> Iterator[tuple[float, str, int, bytes]]:
    import can

    try:
        for msg in can.LogReader(str(path)):
            if msg.is_error_frame:
                continue
            channel = "" if msg.channel is None else str(msg.channel)
            yield msg.timestamp, channel, msg.arbitration_id, bytes(msg.data)
    except Exception as exc:  # each python-can reader has its own errors (BLFParseError, struct.error, ...)
        raise ValueError(f"{path}: not a readable {path.suffix} log: {exc}") from None


def log_line(t: float, iface: str, can_id: int, data: bytes) -> str:
    """One frame as a `candump -L` line, e.g. `(1797127000.000100) vcan0 701#05`."""
    ident = f"{can_id:08X}" if can_id > 0x7FF else f"{can_id:03X}"
    return f"({t:.6f}) {iface} {ident}#{data.hex().upper()}"


# Units of the CiA 402 objects (the EDS has none): positions in encoder counts, scaled to the axis's
# unit by its counts_per_unit; times as CiA 301 defines them.
OBJECT_UNITS = {
    **dict.fromkeys((0x6062, 0x6064, 0x607A, 0x60F4, 0x6065, 0x607D), "counts"),
    **dict.fromkeys((0x606C, 0x607F, 0x6081), "counts/s"),
    **dict.fromkeys((0x6083, 0x6084, 0x6085, 0x60C5), "counts/s^2"),
    **dict.fromkeys((0x1017, 0x6066), "ms"),
    **dict.fromkeys((0x1006, 0x1007), "us"),
}


def value_meaning(index: int, subindex: int, value) -> str | None:
    """What a value of a well-known object means (device type, drive state, mode, error code)."""
    from .master import drive_state

    if not isinstance(value, int):
        return None
    if index == 0x1000:
        return device_type(value)
    if index == 0x6041:
        return drive_state(value)
    if index in (0x6060, 0x6061):
        return MODES.get(value, "unsupported mode")
    if (index == 0x603F or (index == 0x1003 and subindex)) and value:
        return emcy_meaning(value & 0xFFFF)
    return None
