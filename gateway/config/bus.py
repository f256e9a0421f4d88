"""`can:` section: the CAN adapter the gateway and the simulated drives use."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from .base import Section


class CanConfig(Section):
    """python-can bus parameters.

    interface: python-can interface name: "virtual" (in-process, the embedded default) or
      "socketcan" (Linux SocketCAN, e.g. vcan0 or can0).
    channel: channel name ("vcan0", "can0", or any name for "virtual").
    bitrate: nominal bit rate, bit/s (used for the bus-load budget; SocketCAN sets it with `ip link`).
    """

    interface: Literal["virtual", "socketcan"] = "virtual"
    channel: str = "cellgate"
    bitrate: Annotated[int, Field(ge=10_000, le=1_000_000)] = 1_000_000
