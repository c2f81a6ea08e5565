"""Opening the CAN bus: the one place that turns a :class:`CanConfig` into a python-can bus.

Emulator and real actuator differ only in configuration. The default is a
server for python-can's ``remote`` interface on loopback (a cross-process virtual
bus, no kernel module needed); ``interface: socketcan, channel: vcan0`` (or ``can0``
for hardware) works by config alone. python-can errors are translated into
:class:`CanBusError` at this boundary.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from urllib.parse import urlparse

import can

from exolink.can_loopback import RawFrame, recv_raw_via_messages
from exolink.config import CanConfig, leaves_loopback
from exolink.errors import ConfigError, ExoError


def _bus_io_errors() -> tuple[type[BaseException], ...]:
    errors: tuple[type[BaseException], ...] = (can.CanError, OSError)
    try:
        # python-can-remote signals a vanished server with its own exception type.
        from can_remote.websocket import WebsocketClosed
    except ImportError:
        return errors
    return (*errors, WebsocketClosed)


# What bus.recv()/bus.send() raise when the bus itself fails; catch these, not Exception.
BUS_IO_ERRORS = _bus_io_errors()


class CanBusError(ExoError, ConnectionError):
    """The CAN bus could not be opened or used (interface, driver or server problem)."""


def open_bus(can_config: CanConfig) -> can.BusABC:
    """Open the bus described by ``can_config``; the caller owns (and shuts down) the bus."""
    interface = can_config.interface
    if leaves_loopback(interface):
        # Re-checked here because a config object can be built without validation.
        raise ConfigError(f"CAN interface {interface!r} is forbidden: it leaves loopback")
    kwargs: dict[str, object] = {"receive_own_messages": can_config.receive_own_messages}
    if can_config.bitrate is not None:
        kwargs["bitrate"] = can_config.bitrate
    try:
        return can.Bus(interface=interface, channel=can_config.channel, **kwargs)
    except can.CanInterfaceNotImplementedError as exc:
        raise ConfigError(
            f"CAN interface {interface!r} is not available on this machine: {exc}"
        ) from exc
    except (can.CanError, OSError) as exc:
        raise CanBusError(f"cannot open CAN bus {interface}:{can_config.channel}: {exc}") from exc
    except ValueError as exc:
        raise ConfigError(
            f"invalid CAN settings for {interface}:{can_config.channel}: {exc}"
        ) from exc


@contextmanager
def bus_of(can_config: CanConfig) -> Iterator[can.BusABC]:
    """``open_bus`` for the length of a ``with``: shut down at the end, also when the
    bus went away under it (a dead bus server), which is logged, not raised: a service
    that ran on safely without its bus exits cleanly."""
    bus = open_bus(can_config)
    try:
        yield bus
    finally:
        try:
            bus.shutdown()
        except (*BUS_IO_ERRORS, OSError) as exc:
            logging.getLogger(__name__).warning(
                "CAN bus %s:%s was already gone at shutdown: %r",
                can_config.interface,
                public_channel(can_config.channel),
                exc,
            )
            can.BusABC.shutdown(bus)  # marks it shut down (no second try at exit)


def send_together(bus: can.BusABC, messages: list[can.Message]) -> None:
    """Send frames that leave at the same moment; one datagram where the bus can
    (exo-loopback's ``send_frames``), one ``send`` each elsewhere."""
    send_frames = getattr(bus, "send_frames", None)
    if send_frames is not None:
        send_frames(messages)
        return
    for message in messages:
        bus.send(message)


def send_raw(bus: can.BusABC, frames: list[tuple[int, bytes]]) -> None:
    """``send_together`` for classic data frames with standard ids given as (id, data):
    no Message is made on exo-loopback (``send_raw``); elsewhere one per frame."""
    native = getattr(bus, "send_raw", None)
    if native is not None:
        native(frames)
        return
    send_together(
        bus,
        [
            can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
            for arbitration_id, data in frames
        ],
    )


def recv_raw(bus: can.BusABC, limit: int, timeout: float = 0.0) -> list[RawFrame]:
    """Every frame the bus holds, up to ``limit``, as (id, flags, data, time stamp) tuples,
    waiting up to ``timeout`` for the first: exo-loopback's ``recv_raw`` makes no
    Message; any other bus's frames are converted (``can_loopback.raw_of``)."""
    native = getattr(bus, "recv_raw", None)
    if native is not None:
        return native(limit, timeout)
    return recv_raw_via_messages(bus, limit, timeout, lambda n: recv_pending(bus, n))


def recv_pending(bus: can.BusABC, limit: int) -> list[can.Message]:
    """Every frame the bus already holds, up to ``limit``, without waiting: one call on
    exo-loopback (``recv_pending``), ``recv(timeout=0)`` until empty elsewhere."""
    pending = getattr(bus, "recv_pending", None)
    if pending is not None:
        return pending(limit)
    frames = []
    while len(frames) < limit:
        frame = bus.recv(timeout=0.0)
        if frame is None:
            break
        frames.append(frame)
    return frames


def bus_loss_stats(bus: can.BusABC) -> dict[str, int]:
    """What a bus client lost or dropped, where its interface counts it (exo-loopback)."""
    stats = getattr(bus, "stats", None)
    if not callable(stats):
        return {}
    return {f"bus_{key}": int(value) for key, value in stats().items()}


# Servers for python-can's ``remote`` interface, by the name topology.yaml uses.
CAN_SERVERS = {
    # The stack's own single-threaded relay (deploy/can_relay): the same protocol and
    # virtual-channel semantics at a fraction of the CPU; see docs/can.md.
    "exo-relay": "deploy.can_relay",
    # python-can-remote's stock server.
    "python-can-remote": "can_remote",
}


def public_channel(channel: str) -> str:
    """The channel as logs and reports may show it: a bus secret in a ``ws://`` URL's
    path (deploy/can_relay) is replaced by ``***``."""
    if "://" not in channel:
        return channel
    parsed = urlparse(channel)
    if parsed.path in ("", "/"):
        return channel
    return parsed._replace(path="/***").geturl()


def remote_server_command(port: int, channel: str = "exo", server: str = "exo-relay") -> list[str]:
    """argv that starts a ``remote``-interface CAN server on loopback serving a virtual bus."""
    if not (isinstance(port, int) and 0 < port < 65536):
        raise ConfigError(f"CAN server port must be 1..65535, got {port!r}")
    if not channel:
        raise ConfigError("CAN server channel must not be empty")
    if server not in CAN_SERVERS:
        raise ConfigError(f"unknown CAN server {server!r}; known: {', '.join(CAN_SERVERS)}")
    # -H 127.0.0.1 is essential: by default python-can-remote listens on every interface.
    return [
        sys.executable,
        "-m",
        CAN_SERVERS[server],
        "-i",
        "virtual",
        "-c",
        channel,
        "-H",
        "127.0.0.1",
        "-p",
        str(port),
    ]


def remote_channel_url(port: int) -> str:
    """The ``channel`` a client passes to reach :func:`remote_server_command`'s server."""
    return f"ws://127.0.0.1:{port}/"
