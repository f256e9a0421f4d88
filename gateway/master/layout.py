"""PDO layouts the master can configure: which objects travel in which PDO, and how often.

`standard` is the drive EDS default (CiA 402 CSP): RPDO1 = controlword + target position (6 bytes),
TPDO1 = statusword + position actual (6 bytes), both on every SYNC (transmission type 1).

`lean` trims the cyclic frames to what CSP needs every cycle so five axes fit a shorter cycle:
RPDO1 = target position only (4 bytes, every SYNC), RPDO2 = controlword (2 bytes, sent only when
the controlword changes; the drive applies it on the next SYNC), TPDO1 = position actual only
(4 bytes, every SYNC), TPDO2 = statusword (2 bytes, event-driven: transmission type 255, sent by the
drive when it changes; faults also arrive at once by EMCY). It needs a drive that supports
event-driven TPDOs. Five axes then need 1005 bits worst case per cycle instead of 1205, so at 80%
the cycle can drop from 1.51 ms to 1.26 ms; 1 ms for five axes needs CAN FD or two buses.
"""

from __future__ import annotations

from dataclasses import dataclass

CONTROLWORD = (0x6040, 0, 16)
TARGET_POSITION = (0x607A, 0, 32)
STATUSWORD = (0x6041, 0, 16)
POSITION_ACTUAL = (0x6064, 0, 32)


@dataclass(frozen=True)
class PdoSpec:
    """One PDO: its number (1..4), mapped objects (index, subindex, bits) and transmission type.

    every: the PDO is on the bus once every `every` cycles (0 = only when its content changes).
    """

    number: int
    objects: tuple[tuple[int, int, int], ...]
    trans_type: int
    every: int = 1

    @property
    def n_bytes(self) -> int:
        return sum(bits for _, _, bits in self.objects) // 8


@dataclass(frozen=True)
class PdoLayout:
    """RPDOs (gateway to drive) and TPDOs (drive to gateway) of one axis."""

    name: str
    rpdos: tuple[PdoSpec, ...]
    tpdos: tuple[PdoSpec, ...]


STANDARD = PdoLayout(
    "standard",
    rpdos=(PdoSpec(1, (CONTROLWORD, TARGET_POSITION), trans_type=1),),
    tpdos=(PdoSpec(1, (STATUSWORD, POSITION_ACTUAL), trans_type=1),),
)

LEAN = PdoLayout(
    "lean",
    rpdos=(
        PdoSpec(1, (TARGET_POSITION,), trans_type=1),
        PdoSpec(2, (CONTROLWORD,), trans_type=1, every=0),
    ),
    tpdos=(
        PdoSpec(1, (POSITION_ACTUAL,), trans_type=1),
        PdoSpec(2, (STATUSWORD,), trans_type=255, every=0),
    ),
)

LAYOUTS: dict[str, PdoLayout] = {layout.name: layout for layout in (STANDARD, LEAN)}
