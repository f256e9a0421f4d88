"""Opening Zenoh sessions the cellgate way: multicast scouting off, explicit loopback endpoints."""

from __future__ import annotations

import json

from gateway.config import CellConfig


def zenoh_config(cfg: CellConfig, hub: bool = False):
    """The zenoh.Config for this cell: the daemon (hub=True) listens on the hub endpoint, others connect.

    Multicast scouting is always disabled. With `zenoh.config_file` set, that file is the base
    (authentication, access control) and the endpoint settings are applied on top.
    """
    import zenoh

    z = cfg.zenoh
    conf = zenoh.Config.from_file(str(cfg.resolve(z.config_file))) if z.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(z.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if hub:
        conf.insert_json5("listen/endpoints", json.dumps([z.endpoint]))
        conf.insert_json5("connect/endpoints", "[]")
    else:
        # Peers listen only on an ephemeral loopback port, so nothing binds a public address.
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"] if z.mode == "peer" else []))
        conf.insert_json5("connect/endpoints", json.dumps([z.endpoint]))
    return conf


def open_session(cfg: CellConfig, hub: bool = False):
    """Open a Zenoh session for this cell (see zenoh_config)."""
    import zenoh

    return zenoh.open(zenoh_config(cfg, hub=hub))
