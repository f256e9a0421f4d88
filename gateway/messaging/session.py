"""Opening Zenoh sessions the cellgate way: multicast scouting off, explicit loopback endpoints.

With `zenoh.config_file` set, that JSON5 file is the base of every session. File paths inside it
(the users dictionary, TLS keys and certificates) are taken from the file's own directory, so a
process started from any working directory finds them. Only the hub (the daemon) reads the users
dictionary; every other process authenticates with the `user:password` of its credentials file.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

from gateway.config import CellConfig, ConfigError
from gateway.config.zenoh import CREDENTIALS_ENV, endpoint_host
from gateway.errors import CellgateError

PATH_KEYS = (
    "transport/auth/usrpwd/dictionary_file",
    "transport/auth/pubkey/public_key_file",
    "transport/auth/pubkey/private_key_file",
    "transport/auth/pubkey/known_keys_file",
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
)
"""Keys of the Zenoh config that hold file paths (resolved against the config file's directory)."""
DICTIONARY_KEY = PATH_KEYS[0]
USER_KEY = "transport/auth/usrpwd/user"


def base_config(cfg: CellConfig):
    """The zenoh.Config of `zenoh.config_file` (or Zenoh's defaults) with its file paths made absolute."""
    import zenoh

    if cfg.zenoh.config_file is None:
        return zenoh.Config()
    file = cfg.resolve(cfg.zenoh.config_file)
    try:
        conf = zenoh.Config.from_file(str(file))
    except Exception as exc:  # zenoh raises ZError with its parser's message
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"{file}: not a usable Zenoh config: {first}") from None
    for key in PATH_KEYS:
        value = json.loads(conf.get_json(key))
        if isinstance(value, str) and not Path(value).expanduser().is_absolute():
            conf.insert_json5(key, json.dumps(str((file.parent / Path(value).expanduser()).resolve())))
    return conf


def authenticated(conf) -> bool:
    """Whether a Zenoh config has user/password authentication for incoming sessions (a dictionary)."""
    return json.loads(conf.get_json(DICTIONARY_KEY)) is not None


def credentials_of(cfg: CellConfig) -> tuple[str, str] | None:
    """(user, password) of this process: the file named by $CELLGATE_ZENOH_CREDENTIALS, else
    zenoh.credentials_file, else None. ConfigError (never the file's content) if it is unusable."""
    named = os.environ.get(CREDENTIALS_ENV) or cfg.zenoh.credentials_file
    if not named:
        return None
    file = Path(named).expanduser() if os.environ.get(CREDENTIALS_ENV) else cfg.resolve(named)
    try:
        lines = [ln for ln in file.read_text(encoding="utf-8").splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(
            f"{file}: cannot read Zenoh credentials: {getattr(exc, 'strerror', None) or exc}"
        ) from None
    user, sep, password = lines[0].strip().partition(":") if len(lines) == 1 else ("", "", "")
    if not (sep and user and password):
        raise ConfigError(f"{file}: Zenoh credentials must be one `user:password` line")
    return user, password


def zenoh_config(cfg: CellConfig, hub: bool = False):
    """The zenoh.Config for this cell: the daemon (hub=True) listens on the hub endpoint, others connect.

    Multicast scouting is always disabled. The hub is a peer that routes for every other session.
    The others run in zenoh.mode (client mode with authentication: then every message passes the
    hub's access control) and listen nowhere in client mode, only on an ephemeral loopback port in
    peer mode. A remote endpoint (zenoh.allow_remote) needs authentication (ConfigError if not).
    """
    z = cfg.zenoh
    conf = base_config(cfg)
    creds = None if hub else credentials_of(cfg)
    if z.allow_remote and not authenticated(conf):
        raise ConfigError(
            f"{cfg.resolve(z.config_file)}: zenoh.allow_remote needs authentication: set "
            f"{DICTIONARY_KEY} (user/password)"
        )
    conf.insert_json5("scouting/multicast/enabled", "false")
    if hub:
        conf.insert_json5("mode", json.dumps("peer"))
        conf.insert_json5("listen/endpoints", json.dumps([z.endpoint]))
        conf.insert_json5("connect/endpoints", "[]")
        return conf
    secure = authenticated(conf) or creds is not None or json.loads(conf.get_json(USER_KEY)) is not None
    mode = "client" if secure else z.mode
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5(DICTIONARY_KEY, "null")  # the users' passwords are the hub's alone
    # The hub enforces the access control; here it would judge the hub, a peer with no user name.
    conf.insert_json5("access_control/enabled", "false")
    if creds is not None:
        conf.insert_json5(USER_KEY, json.dumps(creds[0]))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(creds[1]))
    conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"] if mode == "peer" else []))
    conf.insert_json5("connect/endpoints", json.dumps([z.endpoint]))
    return conf


class HubUnreachable(CellgateError, ConnectionError):
    """The hub cannot listen, or a client-mode session could not join it; one line saying why."""


def open_session(cfg: CellConfig, hub: bool = False):
    """Open a Zenoh session for this cell (see zenoh_config).

    A client-mode session needs the hub at once: HubUnreachable (one line: nothing listens, or the
    hub refused the credentials) if it cannot join. A peer-mode session keeps trying in the background.
    """
    import zenoh

    conf = zenoh_config(cfg, hub=hub)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        if hub:
            reason = str(exc).strip().splitlines()[0].split(" at /")[0] if str(exc).strip() else "ZError"
            raise HubUnreachable(f"cannot listen on {cfg.zenoh.endpoint}: {reason}") from None
        raise HubUnreachable(why_not_connected(cfg)) from None


def hub_listening(cfg: CellConfig, timeout: float = 1.0) -> bool:
    """Whether anything accepts a TCP connection at the cell's Zenoh endpoint (True for an endpoint
    that is not TCP-based: there is nothing to try)."""
    endpoint = cfg.zenoh.endpoint
    if not endpoint.startswith(("tcp/", "tls/")):
        return True
    port = int(endpoint.rsplit(":", 1)[1])
    try:
        socket.create_connection((endpoint_host(endpoint), port), timeout=timeout).close()
    except OSError:
        return False
    return True


def not_listening(cfg: CellConfig) -> str:
    return f"no gateway daemon listening at {cfg.zenoh.endpoint} (is `cellgate run` running?)"


def why_not_connected(cfg: CellConfig) -> str:
    """One line on why a session could not join the hub: nothing listens, or the hub refused us."""
    endpoint = cfg.zenoh.endpoint
    if not hub_listening(cfg):
        return not_listening(cfg)
    creds = credentials_of(cfg)
    user = f"user {creds[0]!r}" if creds else "no user (zenoh.credentials_file is not set)"
    return (
        f"the gateway daemon at {endpoint} refused this session: authentication failed for {user}; "
        "check the credentials against the daemon's users"
    )
