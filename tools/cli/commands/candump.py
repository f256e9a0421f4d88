"""`cellgate candump [--config CFG] [--file LOG]`: CAN frames decoded as CANopen by the drive EDS.

Reads a live bus (the config's `can:` section, e.g. socketcan vcan0) or a `candump -L` log file and
prints one line per frame: NMT commands, SYNC, EMCY with the error code's meaning, heartbeat and
boot-up with the NMT state, PDOs field by field (the gateway's configured PDO layout, else the EDS
default mapping), SDO requests and responses with the object's name and abort codes' meaning.
With --json, one JSON object per frame.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
from collections.abc import Iterator

from ..common import CliError, add_config, add_json, config_of, integer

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


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("candump", help="decode CAN traffic as CANopen (live bus or candump -L log)")
    add_config(p)
    add_json(p)
    p.add_argument("--file", metavar="LOG", help="a `candump -L` log file instead of the live bus")
    p.add_argument("--count", type=integer, metavar="N", help="stop after N frames")
    p.add_argument(
        "--layout",
        choices=("config", "eds"),
        default="config",
        help="PDO mapping: the gateway's configured layout (default) or the EDS defaults",
    )
    p.set_defaults(func=run)


class Decoder:
    """CANopen meaning of frames, from the drive EDS and the node ids of the config."""

    def __init__(self, cfg, layout: str = "config"):
        import canopen

        from gateway.master.layout import LAYOUTS

        self.od = canopen.import_od(str(cfg.resolve(cfg.drives.eds)))
        self.axes = {cfg.axes[n].node_id: n for n in cfg.axes}
        self.pdo_maps: dict[tuple[str, int], list[tuple[int, int, int]]] = {}
        for kind, base in (("RPDO", 0x1600), ("TPDO", 0x1A00)):
            for number in range(1, 5):
                self.pdo_maps[(kind, number)] = self._eds_map(base + number - 1)
        if layout == "config":
            spec = LAYOUTS[cfg.gateway.pdo_layout]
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
            from canopen.emcy import EmcyError

            code, register = struct.unpack_from("<HB", data)
            meaning = (
                "error reset / no error"
                if code & 0xFF00 == 0
                else EMCY_CODES.get(code) or EmcyError(code, register, b"", 0).get_desc()
            )
            return {
                "type": "EMCY",
                **who,
                "code": f"0x{code:04X}",
                "meaning": meaning,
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
            from canopen.sdo.exceptions import SdoAbortedError

            code = struct.unpack_from("<I", data, 4)[0]
            out["abort"] = str(SdoAbortedError(code))
        elif data[0] & 0x02:  # expedited: the value is in the frame
            size = 4 - ((data[0] >> 2) & 0x3) if data[0] & 0x01 else 4
            out["value"] = self._value(index, subindex, bytes(data[4 : 4 + size]))
        return out


def read_log(path: str) -> Iterator[tuple[float, str, int, bytes]]:
    """(time, interface, CAN id, data) of each `(t) iface ID#DATA` line of a candump -L log."""
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, start=1):
            parts = line.split()
            if not parts:
                continue
            try:
                ident, _, data = parts[2].partition("#")
                if data.startswith("R"):
                    data = ""
                yield float(parts[0].strip("()")), parts[1], int(ident, 16), bytes.fromhex(data)
            except (IndexError, ValueError):
                raise CliError(f"{path}:{n}: not a candump -L line: {line.strip()!r}") from None


def live(cfg) -> Iterator[tuple[float, str, int, bytes]]:
    from gateway.canbus import open_bus

    bus = open_bus(cfg.can)
    try:
        while True:
            msg = bus.recv(1.0)
            if msg is not None:
                yield msg.timestamp, cfg.can.channel, msg.arbitration_id, bytes(msg.data)
    finally:
        bus.shutdown()


def text(t: float, iface: str, can_id: int, d: dict) -> str:
    kind = d.pop("type")
    node = d.pop("node", None)
    axis = d.pop("axis", None)
    who = f" node {node}" + (f" ({axis})" if axis else "") if node else ""
    fields = d.pop("fields", None)
    rest = " ".join(f"{k}={v}" for k, v in d.items())
    if isinstance(fields, dict):
        rest = " ".join(f"{k}={v}" for k, v in fields.items()) + (f" {rest}" if rest else "")
    elif fields:
        rest = f"data={fields}"
    return f"({t:.6f}) {iface} {can_id:03X} {kind}{who} {rest}".rstrip()


def run(args: argparse.Namespace) -> int:
    cfg = config_of(args)
    decoder = Decoder(cfg, args.layout)
    frames = read_log(args.file) if args.file else live(cfg)
    try:
        for n, (t, iface, can_id, data) in enumerate(frames, start=1):
            d = decoder.decode(can_id, data)
            if args.json:
                print(json.dumps({"t": t, "iface": iface, "id": can_id, **d}, default=str))
            else:
                print(text(t, iface, can_id, d))
            if args.count and n >= args.count:
                break
    except BrokenPipeError:
        sys.stderr.close()
    return 0
