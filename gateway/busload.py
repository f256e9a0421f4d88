"""The CAN bus budget of one cycle: frame bit counts from the PDO layout and the bit rate.

A classic CAN frame with an 11-bit identifier and n data bytes takes 47 + 8n bits before bit
stuffing and up to 47 + 8n + floor((34 + 8n - 1) / 4) bits with worst-case stuffing (docs/rt-loop.md).
One cycle carries one SYNC (0 bytes; 1 with its counter, gateway.master.layout) and, per axis,
the PDOs due in that cycle. The gateway refuses
a configuration whose worst-case share of the cycle exceeds `gateway.max_bus_load`.
"""

from __future__ import annotations

from dataclasses import dataclass

from gateway.config import AXIS_NAMES, CellConfig
from gateway.errors import CellgateError
from gateway.master.layout import LAYOUTS, PdoLayout, layout_of


class BusLoadError(CellgateError, ValueError):
    """The configured cycle does not fit the bus; the message carries the arithmetic."""


def frame_bits(n_bytes: int) -> tuple[int, int]:
    """(nominal, worst-case stuffed) bit count of a classic 11-bit-id CAN frame with n data bytes."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 data bytes, got {n_bytes}")
    nominal = 47 + 8 * n_bytes
    return nominal, nominal + (34 + 8 * n_bytes - 1) // 4


@dataclass(frozen=True)
class BusLoad:
    """Bus time of the busiest cycle (every periodic PDO due at once) against the cycle time."""

    layout: str
    axes: int
    cycle_ms: float
    bitrate: int
    frames: tuple[tuple[str, int, int], ...]
    """(name, data bytes, frames per cycle) of each frame kind."""

    @property
    def nominal_bits(self) -> int:
        return sum(frame_bits(n)[0] * k for _, n, k in self.frames)

    @property
    def worst_bits(self) -> int:
        return sum(frame_bits(n)[1] * k for _, n, k in self.frames)

    @property
    def nominal_ms(self) -> float:
        return 1000.0 * self.nominal_bits / self.bitrate

    @property
    def worst_ms(self) -> float:
        return 1000.0 * self.worst_bits / self.bitrate

    @property
    def nominal_share(self) -> float:
        return self.nominal_ms / self.cycle_ms

    @property
    def worst_share(self) -> float:
        return self.worst_ms / self.cycle_ms

    def min_cycle_ms(self, max_share: float) -> float:
        """The shortest cycle this layout fits at the given worst-case share."""
        return self.worst_ms / max_share

    def arithmetic(self) -> str:
        """The sum spelled out, e.g. `1 SYNC x 55 + 10 x 6-byte PDO x 115 = 1205 bits`."""
        terms = " + ".join(f"{k} x {name}({n} B) x {frame_bits(n)[1]}" for name, n, k in self.frames)
        return (
            f"{terms} = {self.worst_bits} bits worst case ({self.nominal_bits} nominal) at "
            f"{self.bitrate} bit/s = {self.worst_ms:.3f} ms of a {self.cycle_ms:g} ms cycle "
            f"= {100 * self.worst_share:.1f}% ({100 * self.nominal_share:.1f}% nominal)"
        )

    def as_dict(self, max_share: float) -> dict:
        return {
            "layout": self.layout,
            "axes": self.axes,
            "cycle_ms": self.cycle_ms,
            "bitrate": self.bitrate,
            "frames": [{"name": n, "bytes": b, "per_cycle": k} for n, b, k in self.frames],
            "nominal_bits": self.nominal_bits,
            "worst_bits": self.worst_bits,
            "nominal_ms": round(self.nominal_ms, 6),
            "worst_ms": round(self.worst_ms, 6),
            "nominal_share": round(self.nominal_share, 6),
            "worst_share": round(self.worst_share, 6),
            "max_share": max_share,
            "min_cycle_ms": round(self.min_cycle_ms(max_share), 6),
            "fits": self.worst_share <= max_share,
        }


def bus_load(layout: PdoLayout, axes: int, cycle_ms: float, bitrate: int) -> BusLoad:
    """Load of the busiest cycle: SYNC plus every PDO with a period, all due together.

    PDOs sent only on change (every = 0) are not cyclic traffic; they are left out, and a change
    costs one extra frame in that cycle (the reason the lean layout keeps the margin).
    """
    frames: list[tuple[str, int, int]] = [("SYNC", layout.sync_bytes, 1)]
    for kind, specs in (("RPDO", layout.rpdos), ("TPDO", layout.tpdos)):
        for spec in specs:
            if spec.every:
                frames.append((f"{kind}{spec.number}", spec.n_bytes, axes))
    return BusLoad(layout.name, axes, cycle_ms, bitrate, tuple(frames))


def check_bus_load(cfg: CellConfig, layout: PdoLayout | None = None) -> BusLoad:
    """The configured cycle's bus load; BusLoadError (with the arithmetic) if above gateway.max_bus_load."""
    layout = layout or layout_of(cfg)
    load = bus_load(layout, len(AXIS_NAMES), cfg.cycle_ms, cfg.can.bitrate)
    limit = cfg.gateway.max_bus_load
    if load.worst_share > limit:
        lean = LAYOUTS["lean"].with_setpoint_counter() if layout.counted else LAYOUTS["lean"]
        lean = bus_load(lean, len(AXIS_NAMES), cfg.cycle_ms, cfg.can.bitrate)
        hint = (
            f"; the lean PDO layout (gateway.pdo_layout: lean) needs {lean.min_cycle_ms(limit):.3f} ms"
            if layout.name != "lean"
            else ""
        )
        raise BusLoadError(
            f"bus load {100 * load.worst_share:.1f}% worst case exceeds gateway.max_bus_load "
            f"{100 * limit:.0f}%: {load.arithmetic()}; cycle_ms must be >= "
            f"{load.min_cycle_ms(limit):.3f} with the {layout.name} PDO layout{hint}"
        )
    return load


def _crc15(bits: list[int]) -> int:
    crc = 0
    for bit in bits:
        feedback = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= 0x4599
    return crc


def exact_frame_bits(can_id: int, data: bytes) -> int:
    """Bits a classic 11-bit-id data frame takes on the bus, with its actual stuff bits and the
    3-bit intermission: between frame_bits()'s nominal and worst case (used to measure bus load)."""
    if not 0 <= can_id <= 0x7FF or len(data) > 8:
        raise ValueError(f"not a classic 11-bit CAN frame: id 0x{can_id:X}, {len(data)} bytes")

    def msb_first(value: int, width: int) -> list[int]:
        return [(value >> i) & 1 for i in range(width - 1, -1, -1)]

    # SOF, identifier, RTR, IDE, r0, DLC, data: then the CRC over all of them; stuffing covers SOF..CRC
    bits = [0, *msb_first(can_id, 11), 0, 0, 0, *msb_first(len(data), 4)]
    for byte in data:
        bits += msb_first(byte, 8)
    bits += msb_first(_crc15(bits), 15)
    stuffed, run, last = 0, 0, -1
    for bit in bits:
        run = run + 1 if bit == last else 1
        last = bit
        if run == 5:  # a complementary stuff bit follows, and starts the next run
            stuffed += 1
            last, run = 1 - bit, 1
    return len(bits) + stuffed + 13  # CRC delimiter, ACK slot and delimiter, EOF (7), intermission (3)
