"""A PDO's mapped values packed and unpacked with one `struct` (the drives' SYNC path).

canopen's `PdoVariable` reads and writes its bits of the frame one variable at a time, and the
LocalNode's `set_data` / `get_data` encode each value again: together 72 % of a SYNC's handling in
the simulated drives (py-spy over `cellgate run --sim-drives`), CPU that inside UML the drives share
with the gateway's loop. A map of byte-aligned number types (every map of the shipped layouts) is
one `struct.Struct` here; any other map has no codec and keeps canopen's way.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import canopen
from canopen.objectdictionary import ODVariable


@dataclass(frozen=True)
class Entry:
    index: int
    subindex: int
    od: ODVariable
    start: int  # byte offset in the frame
    end: int


@dataclass(frozen=True)
class PdoCodec:
    layout: struct.Struct
    entries: tuple[Entry, ...]

    @classmethod
    def of(cls, pdo: canopen.pdo.PdoMap) -> PdoCodec | None:
        """The codec of a PDO's current map, or None when an entry is not a byte-aligned number."""
        fmt, entries, start = "<", [], 0
        for var in pdo.map:
            if not var.length:
                continue
            packer = ODVariable.STRUCT_TYPES.get(var.od.data_type)
            aligned = isinstance(packer, struct.Struct) and var.offset == start * 8
            if not aligned or packer.size * 8 != var.length:
                return None
            fmt += packer.format.lstrip("<>=!@")
            entries.append(Entry(var.index, var.subindex, var.od, start, start + packer.size))
            start += packer.size
        return cls(struct.Struct(fmt), tuple(entries))

    def unpack(self, data: bytes | bytearray) -> tuple[int, ...]:
        return self.layout.unpack_from(data)

    def pack(self, values: list[int]) -> bytes:
        return self.layout.pack(*values)
