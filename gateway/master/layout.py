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

With set-point extrapolation on (`gateway.setpoint_extrapolation_ms` above 0) `layout_of`
adds one byte to the RPDO that carries the target, the set-point counter 0x2001:1 (the SYNC counter
the set-point is meant for), and one to the TPDO that carries the position, 0x2001:3 (the counter of
the SYNC it sampled at); the SYNC carries its CiA 301 counter (1..gateway.cia.SYNC_COUNTER_OVERFLOW).
A drive bridges a SYNC it got no set-point for (gateway.rt.loop), and every position is measured
against the SYNC it answers, however late it comes. The standard layout's PDOs are then 7 bytes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

CONTROLWORD = (0x6040, 0, 16)
TARGET_POSITION = (0x607A, 0, 32)
SETPOINT_COUNTER = (0x2001, 1, 8)
SAMPLE_COUNTER = (0x2001, 3, 8)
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
    counted: bool = False
    """The SYNC carries its counter and the target's RPDO the set-point counter."""

    @property
    def sync_bytes(self) -> int:
        return 1 if self.counted else 0

    def with_setpoint_counter(self) -> PdoLayout:
        """This layout with the counters mapped after the target and the position actual value."""

        def add(specs: tuple[PdoSpec, ...], after: tuple, counter: tuple) -> tuple[PdoSpec, ...]:
            return tuple(
                replace(spec, objects=(*spec.objects, counter)) if after in spec.objects else spec
                for spec in specs
            )

        return replace(
            self,
            rpdos=add(self.rpdos, TARGET_POSITION, SETPOINT_COUNTER),
            tpdos=add(self.tpdos, POSITION_ACTUAL, SAMPLE_COUNTER),
            counted=True,
        )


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


def layout_of(cfg) -> PdoLayout:
    """The configured layout (gateway.pdo_layout), counted while drives extrapolate set-points."""
    layout = LAYOUTS[cfg.gateway.pdo_layout]
    return layout.with_setpoint_counter() if cfg.extrapolation_cycles else layout
