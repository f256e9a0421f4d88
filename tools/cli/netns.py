#!/usr/bin/env python3
"""Run a command in a private network namespace that holds loopback alone, with multicast on it.

    python -m cellgate.netns -- CMD [ARG ...]

python-can's `udp_multicast` bus connects processes on a host without SocketCAN (the simulated
drives in one process, the gateway in another), but its IPv4 multicast would leave the machine on
any real interface. Inside this namespace only `lo` exists: the shell recipe is
`unshare -n; ip link set lo up; ip link set lo multicast on; ip route add 224.0.0.0/4 dev lo`.
Root gets a plain network namespace; other users a user namespace too (`unshare -rn`), where the
kernel allows it. The command's exit status is this script's; 125 when no namespace can be made.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import threading

HARNESS_FAILED = 125
SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"


def command(cmd: list[str]) -> list[str]:
    """`cmd` wrapped to run inside a fresh loopback-only namespace (needs `unshare` and `ip`)."""
    missing = [tool for tool in ("unshare", "ip") if shutil.which(tool) is None]
    if missing:
        raise OSError(f"netns: {' and '.join(missing)} not found (util-linux, iproute2)")
    flags = "-n" if os.geteuid() == 0 else "-rn"
    return ["unshare", flags, "sh", "-c", f'{SETUP} && exec "$@"', "netns", *cmd]


def run(cmd: list[str], **popen) -> int:
    """Run `cmd` inside the namespace; its exit status, or HARNESS_FAILED with the reason on stderr.
    A SIGTERM to this process is passed on, so the command stops what it started (from the main
    thread; elsewhere the signal is left as it is)."""
    try:
        wrapped = command(cmd)
    except OSError as exc:
        print(exc, file=sys.stderr)
        return HARNESS_FAILED
    proc = subprocess.Popen(wrapped, **popen)
    forward = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, lambda *_: proc.terminate()) if forward else None
    try:
        return proc.wait()
    finally:
        if forward:
            signal.signal(signal.SIGTERM, previous)


def available() -> bool:
    """A loopback-only namespace can be made here (a quiet trial run of `true`)."""
    try:
        wrapped = command(["true"])
    except OSError:
        return False
    return subprocess.run(wrapped, check=False, capture_output=True).returncode == 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cmd", nargs=argparse.REMAINDER, help="-- CMD [ARG ...]")
    args = parser.parse_args(argv)
    cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    if not cmd:
        parser.error("give the command after --")
    return run(cmd)


if __name__ == "__main__":
    sys.exit(main())
