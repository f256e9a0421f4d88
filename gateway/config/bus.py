"""`can:` section: the CAN adapter the gateway and the simulated drives use."""

from __future__ import annotations

from typing import Annotated, Literal, get_args

from pydantic import Field

from .base import Section

Interface = Literal["virtual", "socketcan", "udp_multicast"]
BUS_INTERFACES: tuple[str, ...] = get_args(Interface)


class CanConfig(Section):
    """python-can bus parameters."""

    interface: Interface = Field(
        "virtual",
        description='python-can interface: "virtual" (in-process, the embedded default), "socketcan" (Linux '
        'SocketCAN, e.g. vcan0 or can0) or "udp_multicast" (between processes on a host without SocketCAN; '
        "only inside a loopback-only network namespace, see gateway.canbus).",
    )
    channel: str = Field(
        "cellgate",
        description='Channel: "vcan0", "can0", any name for "virtual", an IPv4 multicast group such as '
        '"239.74.163.2" for "udp_multicast".',
    )
    bitrate: Annotated[int, Field(ge=10_000, le=1_000_000)] = Field(
        1_000_000,
        description="Nominal bit rate, bit/s (for the bus-load budget; SocketCAN sets it with `ip link`).",
    )


bitrate: Annotated[int, Field(ge=10_000, le=1_000_000)] = 1_000_000
