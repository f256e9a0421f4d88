"""`zenoh:` section: how every cellgate process joins the Zenoh network (loopback by default)."""

from __future__ import annotations

import ipaddress
from typing import Annotated, Literal

from pydantic import Field, model_validator

from .base import Section

Endpoint = Annotated[str, Field(pattern=r"^(tcp|udp|tls|quic)/.+:\d+$")]
CREDENTIALS_ENV = "CELLGATE_ZENOH_CREDENTIALS"
"""Environment variable naming this process's credentials file (overrides zenoh.credentials_file)."""


def endpoint_host(endpoint: str) -> str:
    """The host part of `proto/host:port` (IPv6 brackets removed)."""
    return endpoint.split("/", 1)[1].rsplit(":", 1)[0].strip("[]")


def is_loopback(endpoint: str) -> bool:
    host = endpoint_host(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name other than localhost may resolve anywhere


class ZenohConfig(Section):
    """Zenoh session settings (multicast scouting is always off)."""

    mode: Literal["peer", "client"] = Field(
        "peer",
        description="Zenoh mode of every process but the daemon (which is the hub): peer or client.",
    )
    endpoint: Endpoint = Field(
        "tcp/127.0.0.1:7447",
        description="The hub endpoint: the daemon (`cellgate run`) listens here, every other process "
        "connects here. Loopback unless allow_remote.",
    )
    allow_remote: bool = Field(
        False,
        description="Allow an endpoint that is not a loopback address (the hub then listens beyond this "
        "host); only with authentication (transport/auth/usrpwd in config_file).",
    )
    config_file: str | None = Field(
        None,
        description="Optional Zenoh JSON5 config (relative to the cell config) that every process starts "
        "from, e.g. with authentication and access control (config/cell-secure.yaml). Relative paths inside "
        "it are taken from its own directory; cellgate still forces multicast scouting off and sets the "
        "endpoints on top of it.",
    )
    credentials_file: str | None = Field(
        None,
        description="File holding this process's Zenoh user as one `user:password` line (relative to the "
        f"cell config); the environment variable {CREDENTIALS_ENV} overrides it, so each service runs "
        "under its own user with the same cell config.",
    )

    @model_validator(mode="after")
    def _loopback_unless_allowed(self) -> ZenohConfig:
        if not self.allow_remote and not is_loopback(self.endpoint):
            raise ValueError(
                f"{self.endpoint} is not a loopback address; set zenoh.allow_remote: true (with "
                "authentication in zenoh.config_file) to reach beyond this host"
            )
        if self.allow_remote and self.config_file is None:
            raise ValueError(
                "zenoh.allow_remote needs authentication: set zenoh.config_file (transport/auth/usrpwd)"
            )
        return self
