"""The relay's sans-I/O core: python-can-remote's wire protocol, and who gets which frame.

A client is python-can's ``remote`` interface (``can_remote.client.RemoteBus``),
unchanged. It speaks, over one TCP connection:

1. an HTTP/1.1 ``GET`` with ``Upgrade: websocket``, answered with ``101``;
2. WebSocket frames (RFC 6455; client frames masked, server frames not):
   a JSON text ``bus_request`` answered by a ``bus_response``, then CAN frames
   as binary messages ``0x01 | >dIBB (timestamp, id, dlc, flags) | data`` in the
   ``can.binary+json.v1`` protocol, or JSON ``message`` events in ``can.json.v1``.

Every CAN frame a client sends goes to every other open client (and back to itself
when its bus request asked for ``receive_own_messages``), stamped with the relay's
receive time, as python-can's ``virtual`` bus behind the stock server does. Each
client's outbound bytes wait in its own bounded buffer: a client that stops reading
loses frames (counted), and never slows the bus for the others.

Pure: bytes in, bytes out, clock injected. :mod:`deploy.can_relay.server` owns the
sockets.
"""

from __future__ import annotations

import base64
import hashlib
import json
import logging
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

from exolink.errors import CanProtocolError, DecodeError

log = logging.getLogger(__name__)

WS_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
BINARY_PROTOCOL = "can.binary+json.v1"
JSON_PROTOCOL = "can.json.v1"
BINARY_MESSAGE_TYPE = 1
CAN_HEADER = struct.Struct(">dIBB")  # timestamp, arbitration id, dlc, flags
CAN_HEADER_SIZE = 1 + CAN_HEADER.size
MAX_CAN_DATA = 64  # CAN FD
IS_EXTENDED_ID, IS_REMOTE_FRAME, IS_ERROR_FRAME, IS_FD, IS_BRS, IS_ESI = (
    0x1, 0x2, 0x4, 0x8, 0x10, 0x20)

OP_CONTINUATION, OP_TEXT, OP_BINARY, OP_CLOSE, OP_PING, OP_PONG = 0x0, 0x1, 0x2, 0x8, 0x9, 0xA
MAX_HTTP_REQUEST = 16 * 1024
MAX_CONTROL_MESSAGE = 64 * 1024  # JSON events; CAN frames are under 80 bytes
DEFAULT_MAX_PENDING = 1 << 20  # bytes per client: ~13 000 frames, seconds of the stack's traffic


class Phase(Enum):
    HTTP = "http"  # waiting for the upgrade request
    HANDSHAKEN = "handshaken"  # waiting for the bus request
    OPEN = "open"
    CLOSED = "closed"


@dataclass
class Client:
    cid: int
    phase: Phase = Phase.HTTP
    protocol: str = BINARY_PROTOCOL
    receive_own: bool = False
    inbound: bytearray = field(default_factory=bytearray)
    outbound: bytearray = field(default_factory=bytearray)
    frames_in: int = 0
    frames_out: int = 0
    dropped: int = 0
    malformed: int = 0
    close_reason: str = ""


@dataclass(frozen=True)
class CanFrame:
    timestamp: float
    arbitration_id: int
    dlc: int
    flags: int
    data: bytes


def accept_key(key: str) -> str:
    return base64.b64encode(hashlib.sha1(key.encode("ascii") + WS_GUID).digest()).decode()


def encode_ws_frame(opcode: int, payload: bytes, mask: bytes | None = None) -> bytes:
    """One final WebSocket frame; ``mask`` (4 bytes) for the client side only."""
    n = len(payload)
    if n <= 125:
        header = bytes((0x80 | opcode, n | (0x80 if mask else 0)))
    elif n <= 0xFFFF:
        header = bytes((0x80 | opcode, 126 | (0x80 if mask else 0))) + struct.pack(">H", n)
    else:
        header = bytes((0x80 | opcode, 127 | (0x80 if mask else 0))) + struct.pack(">Q", n)
    if mask is None:
        return header + payload
    return header + mask + unmask(payload, mask)


def unmask(payload: bytes | bytearray | memoryview, mask: bytes | bytearray) -> bytes:
    """XOR with the repeating 4-byte mask, as one big-integer operation (no byte loop)."""
    n = len(payload)
    if n == 0:
        return b""
    key = (bytes(mask) * (n // 4 + 1))[:n]
    return (int.from_bytes(payload, "big") ^ int.from_bytes(key, "big")).to_bytes(n, "big")


class ProtocolError(DecodeError):
    """The peer broke the WebSocket or python-can-remote protocol; the connection closes."""


def parse_ws_frames(buffer: bytearray) -> list[tuple[int, bytes]]:
    """Take every complete client frame off the front of ``buffer`` (unmasked).

    Leaves an incomplete frame in place. Raises :class:`ProtocolError` for what a
    python-can-remote client never sends: unmasked or fragmented frames, or a
    message longer than any event of the protocol.
    """
    frames: list[tuple[int, bytes]] = []
    view = memoryview(buffer)
    offset = 0
    try:
        while len(buffer) - offset >= 2:
            b1, b2 = view[offset], view[offset + 1]
            fin, opcode, masked, length = b1 & 0x80, b1 & 0x0F, b2 & 0x80, b2 & 0x7F
            head = 2
            if length == 126:
                if len(buffer) - offset < 4:
                    break
                (length,) = struct.unpack_from(">H", buffer, offset + 2)
                head = 4
            elif length == 127:
                if len(buffer) - offset < 10:
                    break
                (length,) = struct.unpack_from(">Q", buffer, offset + 2)
                head = 10
            if not masked:
                raise ProtocolError("client frame is not masked (RFC 6455 5.1)")
            if not fin or opcode == OP_CONTINUATION:
                raise ProtocolError("fragmented messages are not part of the protocol")
            if length > MAX_CONTROL_MESSAGE:
                raise ProtocolError(f"message of {length} bytes is longer than any event")
            end = offset + head + 4 + length
            if end > len(buffer):
                break
            mask = bytes(view[offset + head:offset + head + 4])
            frames.append((opcode, unmask(view[offset + head + 4:end], mask)))
            offset = end
    finally:
        view.release()
    del buffer[:offset]
    return frames


def decode_can_binary(payload: bytes) -> CanFrame:
    if len(payload) < CAN_HEADER_SIZE or payload[0] != BINARY_MESSAGE_TYPE:
        raise CanProtocolError(f"binary message of {len(payload)} bytes is not a CAN frame")
    timestamp, arbitration_id, dlc, flags = CAN_HEADER.unpack_from(payload, 1)
    data = payload[CAN_HEADER_SIZE:]
    if len(data) > MAX_CAN_DATA or arbitration_id > 0x1FFFFFFF:
        raise CanProtocolError(f"CAN frame id {arbitration_id:#x} with {len(data)} data bytes")
    return CanFrame(timestamp, arbitration_id, dlc, flags, bytes(data))


def encode_can_binary(frame: CanFrame) -> bytes:
    return (bytes((BINARY_MESSAGE_TYPE,))
            + CAN_HEADER.pack(frame.timestamp, frame.arbitration_id, frame.dlc, frame.flags)
            + frame.data)


def frame_from_json(payload: dict) -> CanFrame:
    """A ``message`` event's payload (``can.Message`` keyword arguments) as a frame."""
    data = bytes(payload.get("data", b""))
    flags = ((IS_EXTENDED_ID if payload.get("is_extended_id", True) else 0)
             | (IS_REMOTE_FRAME if payload.get("is_remote_frame") else 0)
             | (IS_ERROR_FRAME if payload.get("is_error_frame") else 0)
             | (IS_FD if payload.get("is_fd") else 0)
             | (IS_BRS if payload.get("bitrate_switch") else 0)
             | (IS_ESI if payload.get("error_state_indicator") else 0))
    arbitration_id = int(payload["arbitration_id"])
    if len(data) > MAX_CAN_DATA or not 0 <= arbitration_id <= 0x1FFFFFFF:
        raise CanProtocolError(f"CAN frame id {arbitration_id:#x} with {len(data)} data bytes")
    return CanFrame(float(payload.get("timestamp", 0.0)), arbitration_id,
                    int(payload.get("dlc", len(data))), flags, data)


def frame_to_json(frame: CanFrame) -> dict:
    payload = {"timestamp": frame.timestamp, "arbitration_id": frame.arbitration_id,
               "is_extended_id": bool(frame.flags & IS_EXTENDED_ID),
               "is_remote_frame": bool(frame.flags & IS_REMOTE_FRAME),
               "is_error_frame": bool(frame.flags & IS_ERROR_FRAME),
               "dlc": frame.dlc, "data": list(frame.data)}
    if frame.flags & IS_FD:
        payload.update(is_fd=True, bitrate_switch=bool(frame.flags & IS_BRS),
                       error_state_indicator=bool(frame.flags & IS_ESI))
    return payload


def _event(event_type: str, payload: object) -> bytes:
    return encode_ws_frame(OP_TEXT, json.dumps({"type": event_type, "payload": payload}).encode())


class RelayCore:
    """All clients of one relayed channel; feed it bytes, take each client's output."""

    def __init__(self, channel: str, clock: Callable[[], float],
                 max_pending: int = DEFAULT_MAX_PENDING) -> None:
        self.channel = channel
        self._clock = clock
        self.max_pending = max_pending
        self.clients: dict[int, Client] = {}
        self._next_id = 1
        self.frames_relayed = 0

    @property
    def channel_info(self) -> str:
        return f"exo CAN relay, channel {self.channel!r}"

    def connect(self) -> int:
        cid = self._next_id
        self._next_id += 1
        self.clients[cid] = Client(cid)
        return cid

    def disconnect(self, cid: int) -> Client | None:
        return self.clients.pop(cid, None)

    def receive(self, cid: int, data: bytes) -> None:
        """Bytes read from client ``cid``; replies and relayed frames land in outbounds."""
        client = self.clients[cid]
        if client.phase is Phase.CLOSED:
            return
        client.inbound += data
        try:
            if client.phase is Phase.HTTP:
                self._handshake(client)
            if client.phase in (Phase.HANDSHAKEN, Phase.OPEN):
                for opcode, payload in parse_ws_frames(client.inbound):
                    self._on_message(client, opcode, payload)
                    if client.phase is Phase.CLOSED:
                        break
        except ProtocolError as exc:
            client.malformed += 1
            self._close(client, 1002, str(exc))

    def take_output(self, cid: int) -> bytearray:
        """The client's pending bytes; call :meth:`sent` with how many left the socket."""
        return self.clients[cid].outbound

    def sent(self, cid: int, n: int) -> None:
        del self.clients[cid].outbound[:n]

    def finished(self, cid: int) -> bool:
        """Closed, and everything for it is out: the socket can go."""
        client = self.clients[cid]
        return client.phase is Phase.CLOSED and not client.outbound

    # --- protocol -------------------------------------------------------------
    def _handshake(self, client: Client) -> None:
        end = client.inbound.find(b"\r\n\r\n")
        if end < 0:
            if len(client.inbound) > MAX_HTTP_REQUEST:
                raise ProtocolError("HTTP request headers too long")
            return
        request = bytes(client.inbound[:end]).decode("latin-1")
        del client.inbound[:end + 4]
        lines = request.split("\r\n")
        headers = {}
        for line in lines[1:]:
            name, _, value = line.partition(":")
            headers[name.strip().lower()] = value.strip()
        if not lines[0].startswith("GET ") or headers.get("upgrade", "").lower() != "websocket" \
                or "sec-websocket-key" not in headers:
            client.outbound += (b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\n"
                                b"Connection: close\r\n\r\n")
            client.phase = Phase.CLOSED
            client.close_reason = "not a WebSocket upgrade"
            return
        offered = [p.strip() for p in headers.get("sec-websocket-protocol", JSON_PROTOCOL)
                   .split(",")]
        client.protocol = BINARY_PROTOCOL if BINARY_PROTOCOL in offered else JSON_PROTOCOL
        client.outbound += (
            "HTTP/1.1 101 Switching Protocols\r\nUpgrade: WebSocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Accept: {accept_key(headers['sec-websocket-key'])}\r\n"
            f"Sec-WebSocket-Protocol: {client.protocol}\r\n\r\n").encode("latin-1")
        client.phase = Phase.HANDSHAKEN

    def _on_message(self, client: Client, opcode: int, payload: bytes) -> None:
        if opcode == OP_BINARY:
            if client.phase is not Phase.OPEN:
                raise ProtocolError("CAN frame before the bus request")
            try:
                frame = decode_can_binary(payload)
            except CanProtocolError as exc:
                client.malformed += 1
                if client.malformed <= 5 or client.malformed % 1000 == 0:  # a flood stays quiet
                    log.warning("client %d: dropped malformed frame (%d so far): %s",
                                client.cid, client.malformed, exc)
                return
            self._relay(client, frame)
        elif opcode == OP_TEXT:
            self._on_event(client, payload)
        elif opcode == OP_PING:
            client.outbound += encode_ws_frame(OP_PONG, payload)
        elif opcode == OP_CLOSE:
            status = struct.unpack_from(">H", payload)[0] if len(payload) >= 2 else 1000
            self._close(client, status, "client closed")
        elif opcode != OP_PONG:
            raise ProtocolError(f"unknown opcode {opcode:#x}")

    def _on_event(self, client: Client, payload: bytes) -> None:
        try:
            event = json.loads(payload)
            kind = event["type"]
        except (ValueError, KeyError, TypeError) as exc:
            client.malformed += 1
            client.outbound += _event("error", f"not an event: {exc}")
            return
        if client.phase is Phase.HANDSHAKEN:
            if kind != "bus_request":
                raise ProtocolError(f"expected a bus_request, got {kind!r}")
            config = (event.get("payload") or {}).get("config") or {}
            client.receive_own = bool(config.get("receive_own_messages", False))
            client.phase = Phase.OPEN
            client.outbound += _event("bus_response", {"channel_info": self.channel_info})
            return
        if kind == "message":
            try:
                frame = frame_from_json(event["payload"])
            except (ValueError, KeyError, TypeError) as exc:
                client.malformed += 1
                client.outbound += _event("error", f"bad message: {exc}")
                return
            self._relay(client, frame)
        else:
            # periodic_start/stop: the relay keeps no timers; a client that needs
            # periodic frames sends them itself.
            client.outbound += _event("error", f"{kind!r} is not supported by this relay")

    def _relay(self, sender: Client, frame: CanFrame) -> None:
        sender.frames_in += 1
        self.frames_relayed += 1
        stamped = CanFrame(self._clock(), frame.arbitration_id, frame.dlc, frame.flags,
                           frame.data)
        encoded: dict[str, bytes] = {}
        for client in self.clients.values():
            if client.phase is not Phase.OPEN or (client is sender and not client.receive_own):
                continue
            wire = encoded.get(client.protocol)
            if wire is None:
                wire = (encode_ws_frame(OP_BINARY, encode_can_binary(stamped))
                        if client.protocol == BINARY_PROTOCOL
                        else _event("message", frame_to_json(stamped)))
                encoded[client.protocol] = wire
            if len(client.outbound) + len(wire) > self.max_pending:
                client.dropped += 1
                continue
            client.outbound += wire
            client.frames_out += 1

    def _close(self, client: Client, status: int, reason: str) -> None:
        if client.phase is Phase.CLOSED:
            return
        client.outbound += encode_ws_frame(OP_CLOSE, struct.pack(">H", status)
                                           + reason.encode()[:120])
        client.phase = Phase.CLOSED
        client.close_reason = reason
