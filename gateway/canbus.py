"""Opening the configured CAN bus: one place for every user (master, simulated drives, candump).

Interfaces (`can.interface`):
- `virtual`: python-can's in-process bus, the embedded default (as `LocalBus`, below).
- `socketcan`: Linux SocketCAN (vcan0, can0), as `LeanSocketcanBus` (below).
- `udp_multicast`: python-can's bus between processes on one host without SocketCAN. Its frames
  are IPv4 multicast datagrams, which would leave the machine on any real interface, so it opens
  only inside a network namespace that holds loopback alone (`python -m cellgate.netns -- CMD`).
"""

from __future__ import annotations

import errno
import functools
import queue
import socket
import struct
import time

import can
from can.interfaces.virtual import VirtualBus

from gateway.config.bus import CanConfig

_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
MULTICAST_GROUP = "239.74.163.2"
"""The udp_multicast channel the project's tools use (python-can's default IPv4 group)."""


def open_bus(cfg: CanConfig) -> can.BusABC:
    """A python-can bus for the `can:` section; ValueError naming the section if it cannot be opened."""
    if cfg.interface == "udp_multicast":
        others = foreign_interfaces()
        if others:
            raise ValueError(
                "can: udp_multicast runs only in a network namespace with loopback alone (its multicast "
                f"would leave the machine through {', '.join(others)}); "
                "run under `python -m cellgate.netns --`"
            )
    try:
        if cfg.interface == "virtual":
            bus = LocalBus(channel=cfg.channel)
        elif cfg.interface == "socketcan":
            bus = lean_socketcan_bus()(channel=cfg.channel)
        else:
            bus = can.Bus(interface=cfg.interface, channel=cfg.channel)
    except (OSError, can.CanError, ImportError) as exc:
        why = getattr(exc, "strerror", None) or str(exc)
        raise ValueError(f"can: cannot open {cfg.interface}:{cfg.channel}: {why}") from exc
    enlarge_receive_buffer(bus)
    return bus


class LocalBus(VirtualBus):
    """python-can's virtual bus, handing each receiver a new Message built from the frame's fields
    instead of a `copy.deepcopy` of it. Same frames, same channels (it shares python-can's channel
    registry, so plain virtual buses on the channel hear it and it hears them); the deepcopy was 14 %
    of a simulated-time run, the drives and the master sending about 15 frames a cycle."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        data = bytes(msg.data)  # the sender may reuse its buffer (canopen's PDO maps do)
        all_sent = True
        for bus_queue in self.channel:
            if bus_queue is self.queue and not self.receive_own_messages:
                continue
            copy = can.Message(
                timestamp=timestamp,
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
                channel=self.channel_id,
                dlc=msg.dlc,
                data=data,
                is_fd=msg.is_fd,
                is_rx=bus_queue is not self.queue,
                bitrate_switch=msg.bitrate_switch,
                error_state_indicator=msg.error_state_indicator,
            )
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")


@functools.cache
def lean_socketcan_bus() -> type[can.BusABC]:
    """The LeanSocketcanBus class (python-can's socketcan module is imported on first use)."""
    from can.interfaces.socketcan.socketcan import SocketcanBus, build_can_frame, capture_message

    class LeanSocketcanBus(SocketcanBus):
        """python-can's SocketCAN bus with one system call per frame received or sent.

        Inside UML every system call traps to the guest kernel through the host (92 us each,
        measured 2026-12-25; 0.4 us on the host), and python-can's recv is a clock read, a select
        and a recvmsg, its send a clock read, a select and a send: at the 8 ms cycle the simulated
        drives' process spent the guest's whole CPU on it and fell behind the bus. Here a wait is
        the kernel's (SO_RCVTIMEO on the blocking socket, set again only when the timeout changes:
        a notifier thread always asks the same), a poll (timeout 0) is one recvmsg with
        MSG_DONTWAIT, and a send is one send with MSG_DONTWAIT that falls back to python-can's
        select-and-send only when the socket has no room. A frame that the filters refuse outside
        the kernel restarts the wait (kernel filters, python-can's for socketcan, never do)."""

        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            self._polling = _DontWait(self.socket)
            self._waits: float | None = None
            """The timeout SO_RCVTIMEO holds, s (None: none, a read blocks until a frame comes)."""

        def recv(self, timeout: float | None = None) -> can.Message | None:
            poll = timeout is not None and timeout <= 0
            if not poll and timeout != self._waits:
                us = 0 if timeout is None else max(1, round(timeout * 1e6))  # a zero timeval: no timeout
                tv = struct.pack("@ll", *divmod(us, 1_000_000))
                self.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, tv)
                self._waits = timeout
            while True:
                try:
                    msg = capture_message(self._polling if poll else self.socket, self.channel == "")
                except can.CanOperationError as exc:
                    if exc.error_code in _WOULD_BLOCK:  # nothing queued, or the wait ended
                        return None
                    raise
                if msg is None:
                    return None
                if not msg.channel and self.channel:
                    msg.channel = self.channel
                if self._is_filtered or self._matches_filters(msg):
                    return msg

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            if self.channel != "":  # bound to one interface: no address to give
                data = build_can_frame(msg)
                try:
                    if self.socket.send(data, socket.MSG_DONTWAIT) == len(data):
                        return
                except BlockingIOError:
                    pass  # no room: python-can's select, as long as `timeout` allows
                except OSError as error:
                    raise can.CanOperationError(
                        f"Failed to transmit: {error.strerror}", error.errno
                    ) from error
            super().send(msg, timeout)

    return LeanSocketcanBus


class _DontWait:
    """A socket whose recvmsg never waits, for python-can's capture_message."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock

    def recvmsg(self, bufsize: int, ancbufsize: int):
        return self.sock.recvmsg(bufsize, ancbufsize, socket.MSG_DONTWAIT)


_WOULD_BLOCK = (errno.EAGAIN, errno.EWOULDBLOCK)


def foreign_interfaces() -> list[str]:
    """Network interfaces of this process's namespace other than loopback."""
    return [name for _, name in socket.if_nameindex() if name != "lo"]


def enlarge_receive_buffer(bus: can.BusABC, size: int = 4 << 20) -> None:
    """Give a SocketCAN or udp_multicast socket a large receive buffer, so a process that stalls for
    a moment (one shared CPU inside UML, a loaded machine) queues a second of frames instead of
    dropping them: a dropped RPDO makes the next target two plan steps away (EMCY 0x8400 at speed),
    and the default 208 KiB hold only about 50 ms of a 2 ms cycle's datagrams."""
    sock = getattr(bus, "socket", None)
    if sock is None:  # python-can's UdpMulticastBus keeps its socket in its transport object
        sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is None:
        return  # the virtual bus queues without limit
    for option in (_SO_RCVBUFFORCE, socket.SO_RCVBUF):  # FORCE passes rmem_max where permitted
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, size)
            return
        except OSError:
            continue
