"""`zenoh:` section: how every cellgate process joins the Zenoh network (loopback by default)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from .base import Section

Endpoint = Annotated[str, Field(pattern=r"^(tcp|udp|tls|quic)/.+:\d+$")]


class ZenohConfig(Section):
    """Zenoh session settings.

    mode: "peer" or "client".
    endpoint: the hub endpoint: the gateway daemon (`cellgate run`) listens here and every other
      process (services, CLI, simulators) connects here. Loopback by default.
    config_file: optional path to a full Zenoh JSON5 config (relative to the cell config), e.g.
      with authentication and access control (config/cell-secure.yaml); cellgate still forces
      multicast scouting off and sets the hub endpoint on top of it.
    """

    mode: Literal["peer", "client"] = "peer"
    endpoint: Endpoint = "tcp/127.0.0.1:7447"
    config_file: str | None = None
