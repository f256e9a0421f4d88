"""The CANopen side of the diagnostics subcommands (scan, sdo, nmt, drive).

`Session(cfg)` is a python canopen Network on the configured bus that also keeps the last heartbeat
of every node and hands every received frame to watchers. Nodes are named by node id or axis name
(only the cell's configured nodes), objects by `INDEX[:SUB]` in hex or by their EDS name; values are
decoded by the object's EDS type and given in its unit, with the axis's unit beside counts.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Callable

from gateway.config import AXIS_UNITS, CellConfig

from .common import CliError, finite_float

HEARTBEAT = 0x700


def add_timeout(parser) -> None:
    parser.add_argument(
        "--timeout",
        type=finite_float,
        metavar="S",
        help="wait this long for each SDO answer, s (default gateway.sdo_timeout_s)",
    )


def node_label(cfg: CellConfig, node_id: int) -> str:
    axis = axis_of(cfg, node_id)
    return f"node {node_id}" + (f" ({axis})" if axis else "")


def axis_of(cfg: CellConfig, node_id: int) -> str | None:
    return next((name for name, a in cfg.axes.items() if a.node_id == node_id), None)


def resolve_node(cfg: CellConfig, text: str) -> int:
    """A configured node by id or axis name; CliError listing the cell's nodes otherwise."""
    for name, axis in cfg.axes.items():
        if text == name or text == str(axis.node_id) or text.lower() == f"0x{axis.node_id:x}":
            return axis.node_id
    known = ", ".join(f"{a.node_id} ({n})" for n, a in cfg.axes.items())
    raise CliError(f"unknown node {text!r}; the cell's nodes are {known}")


def load_od(cfg: CellConfig):
    import canopen

    path = cfg.resolve(cfg.drives.eds)
    try:
        return canopen.import_od(str(path))
    except (OSError, ValueError) as exc:
        raise CliError(f"drives.eds: cannot read {path}: {exc}") from None


_OBJECT = re.compile(r"^(?:0x)?([0-9a-fA-F]{1,4})(?::(0x[0-9a-fA-F]+|\d+))?$")


def resolve_object(od, text: str):
    """The EDS variable of `INDEX[:SUB]` (index in hex, sub decimal or 0x) or of an object name."""
    import canopen

    match = _OBJECT.match(text.strip())
    try:
        if match:
            index, sub = int(match.group(1), 16), match.group(2)
            obj = od[index]
        else:
            name, _, sub = text.partition(":")
            obj = od[name]
            sub = sub or None
    except KeyError:
        raise CliError(f"unknown object {text!r}: not in the drive EDS") from None
    if isinstance(obj, canopen.objectdictionary.ODVariable):
        if sub not in (None, "0", "0x0", "0x00"):
            raise CliError(f"object {text!r}: 0x{obj.index:04X} {obj.name} has no sub-indices")
        return obj
    if sub is None:
        subs = ", ".join(f"0x{obj.index:04X}:{v.subindex} {v.name}" for v in obj.values())
        raise CliError(f"object {text!r} is a record; give a sub-index: {subs}")
    try:
        return obj.subindices[int(sub, 0)]  # not obj[sub]: an ODArray makes up any sub-index asked for
    except (KeyError, ValueError):
        raise CliError(f"unknown object {text!r}: 0x{obj.index:04X} has no sub-index {sub}") from None


def var_name(var) -> str:
    """`Record.Sub` for a sub-index, the object's name otherwise (as canopen and the decoder name it)."""
    import canopen.objectdictionary as odt

    parent = var.parent
    return f"{parent.name}.{var.name}" if isinstance(parent, (odt.ODRecord, odt.ODArray)) else var.name


def in_units(cfg: CellConfig, node_id: int, var, value) -> dict:
    """The value with its unit, and in the axis's unit where the object is in counts."""
    from gateway.master.decode import OBJECT_UNITS, value_meaning

    out: dict = {"value": value}
    unit = OBJECT_UNITS.get(var.index)
    if unit:
        out["unit"] = unit
    axis = axis_of(cfg, node_id)
    if unit and unit.startswith("counts") and axis and isinstance(value, int):
        out["axis_value"] = value / cfg.axes[axis].counts_per_unit
        out["axis_unit"] = AXIS_UNITS[axis] + unit.removeprefix("counts")
    meaning = value_meaning(var.index, var.subindex, value)
    if meaning:
        out["meaning"] = meaning
    return out


def parse_value(cfg: CellConfig, node_id: int, var, text: str):
    """A value to write, by the object's type; counts objects also take the axis unit (`2.5mm`)."""
    import canopen.objectdictionary as odt

    from gateway.master.decode import OBJECT_UNITS

    what = f"0x{var.index:04X}:{var.subindex:02X} {var.name}"
    if var.data_type == odt.VISIBLE_STRING:
        return text
    try:
        if var.data_type in odt.FLOAT_TYPES:
            return float(text)
        axis = axis_of(cfg, node_id)
        unit = OBJECT_UNITS.get(var.index, "")
        if axis and unit.startswith("counts"):
            axis_unit = AXIS_UNITS[axis] + unit.removeprefix("counts")
            if text.endswith(axis_unit):
                return round(float(text.removesuffix(axis_unit)) * cfg.axes[axis].counts_per_unit)
        value = int(text, 0)
    except ValueError:
        raise CliError(f"{what}: not a value of its type: {text!r}") from None
    low, high = var.min, var.max
    if low is None or high is None:  # the EDS gives no range: the type's own
        bits = len(var)
        signed = var.data_type in odt.SIGNED_TYPES
        low, high = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
    if not low <= value <= high:
        raise CliError(f"{what}: {value} is outside {low}..{high}")
    return value


class Session:
    """A canopen Network on the configured bus: SDO clients per node, heartbeats, frame watchers."""

    def __init__(self, cfg: CellConfig, timeout: float):
        self.cfg, self.timeout = cfg, timeout
        self.od = load_od(cfg)
        self.heartbeats: dict[int, tuple[int, float]] = {}
        """node id -> (NMT state byte, time.monotonic() received) of its last heartbeat."""
        self._seen: dict[tuple[int, int], float] = {}  # (node id, state byte) -> last received
        self.watchers: list[Callable] = []
        self._cond = threading.Condition()
        self._nodes: dict = {}

    def __enter__(self) -> Session:
        import canopen

        from gateway.canbus import open_bus

        # canopen logs timeouts and aborts itself; the subcommand reports them in one line
        logging.getLogger("canopen").setLevel(logging.CRITICAL)
        self.network = canopen.Network(open_bus(self.cfg.can))
        self.network.NOTIFIER_CYCLE = 0.1
        self.network.connect()
        self.network.notifier.add_listener(self._on_frame)
        return self

    def __exit__(self, *exc) -> None:
        self.network.disconnect()

    def _on_frame(self, msg) -> None:
        can_id = msg.arbitration_id
        if HEARTBEAT < can_id <= HEARTBEAT + 0x7F and msg.data and not msg.is_extended_id:
            with self._cond:
                now, state = time.monotonic(), msg.data[0] & 0x7F
                self.heartbeats[can_id - HEARTBEAT] = (state, now)
                self._seen[(can_id - HEARTBEAT, state)] = now
                self._cond.notify_all()
        for watch in self.watchers:
            watch(msg)

    def send(self, can_id: int, data: bytes) -> None:
        self.network.send_message(can_id, data)

    def sdo(self, node_id: int):
        import canopen

        if node_id not in self._nodes:
            node = canopen.RemoteNode(node_id, self.od)
            self.network.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = self.timeout
            node.sdo.MAX_RETRIES = 1
            self._nodes[node_id] = node
        return self._nodes[node_id].sdo

    def read(self, node_id: int, var):
        """The decoded value of `var` on the node; CliError with the abort's CiA 301 meaning."""
        raw = self._transfer(node_id, var, lambda sdo: sdo.upload(var.index, var.subindex))
        return var.decode_raw(raw)

    def write(self, node_id: int, var, value) -> None:
        raw = var.encode_raw(value)
        self._transfer(node_id, var, lambda sdo: sdo.download(var.index, var.subindex, raw))

    def _transfer(self, node_id: int, var, op):
        import canopen

        what = f"{node_label(self.cfg, node_id)} 0x{var.index:04X}:{var.subindex:02X} {var.name}"
        try:
            return op(self.sdo(node_id))
        except canopen.SdoAbortedError as exc:
            from gateway.master.decode import sdo_abort_meaning

            raise CliError(f"{what}: SDO abort 0x{exc.code:08X}: {sdo_abort_meaning(exc.code)}") from None
        except canopen.SdoCommunicationError as exc:
            state = self.state(node_id)
            why = f" (its heartbeat says {state})" if state else ""
            raise CliError(f"{what}: no SDO answer within {self.timeout:g} s{why}: {exc}") from None

    def state(self, node_id: int) -> str | None:
        """The NMT state of the node's last heartbeat, None if none was received."""
        from gateway.master.decode import NMT_STATES

        seen = self.heartbeats.get(node_id)
        return None if seen is None else NMT_STATES.get(seen[0], f"0x{seen[0]:02X}")

    def wait_any_heartbeat(self, node_id: int, deadline: float) -> bool:
        """Whether a heartbeat of the node has been received by `deadline`."""
        with self._cond:
            while node_id not in self.heartbeats:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def wait_heartbeat(self, node_id: int, state: int, after: float, deadline: float) -> float | None:
        """When a heartbeat (or boot-up, state 0) with `state` arrived after `after`; None at `deadline`."""
        with self._cond:
            while True:
                seen = self._seen.get((node_id, state), 0.0)
                if seen > after:
                    return seen
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
