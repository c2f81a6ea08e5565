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
import binascii
import hashlib
import hmac
import json
import logging
import math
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
    0x1,
    0x2,
    0x4,
    0x8,
    0x10,
    0x20,
)

OP_CONTINUATION, OP_TEXT, OP_BINARY, OP_CLOSE, OP_PING, OP_PONG = 0x0, 0x1, 0x2, 0x8, 0x9, 0xA
MAX_HTTP_REQUEST = 16 * 1024
MAX_CONTROL_MESSAGE = 64 * 1024  # JSON events; CAN frames are under 80 bytes
DEFAULT_MAX_PENDING = 1 << 20  # bytes per client: ~13 000 frames, seconds of the stack's traffic
# A closed client that does not read its close frame is dropped after this long.
CLOSE_GRACE_S = 2.0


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
    closed_at: float | None = None


@dataclass(frozen=True)
class CanFrame:
    timestamp: float
    arbitration_id: int
    dlc: int
    flags: int
    data: bytes


def accept_key(key: str) -> str:
    """RFC 6455's Sec-WebSocket-Accept; the key must be base64 of 16 bytes (4.2.1)."""
    try:
        raw = base64.b64decode(key.encode("ascii"), validate=True)
    except (UnicodeEncodeError, binascii.Error):
        raise ProtocolError("Sec-WebSocket-Key is not base64") from None
    if len(raw) != 16:
        raise ProtocolError(f"Sec-WebSocket-Key holds {len(raw)} bytes, not 16")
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
            mask = bytes(view[offset + head : offset + head + 4])
            frames.append((opcode, unmask(view[offset + head + 4 : end], mask)))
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
    return (
        bytes((BINARY_MESSAGE_TYPE,))
        + CAN_HEADER.pack(frame.timestamp, frame.arbitration_id, frame.dlc, frame.flags)
        + frame.data
    )


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def frame_from_json(payload: object) -> CanFrame:
    """A ``message`` event's payload (``can.Message`` keyword arguments) as a frame.

    Every field is checked for its JSON type and range: the payload comes from any
    client, and nothing it holds may raise anything but :class:`CanProtocolError`.
    """
    if not isinstance(payload, dict):
        raise CanProtocolError(f"a message payload is an object, not {type(payload).__name__}")
    arbitration_id = payload.get("arbitration_id")
    if not _is_int(arbitration_id) or not 0 <= arbitration_id <= 0x1FFFFFFF:
        raise CanProtocolError(f"arbitration_id {arbitration_id!r} is not a CAN id")
    raw = payload.get("data", [])
    if (
        not isinstance(raw, list)
        or len(raw) > MAX_CAN_DATA
        or not all(_is_int(b) and 0 <= b <= 255 for b in raw)
    ):
        raise CanProtocolError(f"data must be a list of at most {MAX_CAN_DATA} bytes")
    data = bytes(raw)
    dlc = payload.get("dlc", len(data))
    if not _is_int(dlc) or not 0 <= dlc <= MAX_CAN_DATA:
        raise CanProtocolError(f"dlc {dlc!r} is not a CAN length")
    timestamp = payload.get("timestamp", 0.0)
    if (
        not isinstance(timestamp, int | float)
        or isinstance(timestamp, bool)
        or not math.isfinite(timestamp)
    ):
        raise CanProtocolError(f"timestamp {timestamp!r} is not a finite number")
    flags = (
        (IS_EXTENDED_ID if payload.get("is_extended_id", True) else 0)
        | (IS_REMOTE_FRAME if payload.get("is_remote_frame") else 0)
        | (IS_ERROR_FRAME if payload.get("is_error_frame") else 0)
        | (IS_FD if payload.get("is_fd") else 0)
        | (IS_BRS if payload.get("bitrate_switch") else 0)
        | (IS_ESI if payload.get("error_state_indicator") else 0)
    )
    if not flags & IS_EXTENDED_ID and arbitration_id > 0x7FF:
        raise CanProtocolError(f"standard id {arbitration_id:#x} is over 11 bits")
    return CanFrame(float(timestamp), arbitration_id, dlc, flags, data)


def frame_to_json(frame: CanFrame) -> dict:
    payload = {
        "timestamp": frame.timestamp,
        "arbitration_id": frame.arbitration_id,
        "is_extended_id": bool(frame.flags & IS_EXTENDED_ID),
        "is_remote_frame": bool(frame.flags & IS_REMOTE_FRAME),
        "is_error_frame": bool(frame.flags & IS_ERROR_FRAME),
        "dlc": frame.dlc,
        "data": list(frame.data),
    }
    if frame.flags & IS_FD:
        payload.update(
            is_fd=True,
            bitrate_switch=bool(frame.flags & IS_BRS),
            error_state_indicator=bool(frame.flags & IS_ESI),
        )
    return payload


def _event(event_type: str, payload: object) -> bytes:
    return encode_ws_frame(OP_TEXT, json.dumps({"type": event_type, "payload": payload}).encode())


class RelayCore:
    """All clients of one relayed channel; feed it bytes, take each client's output."""

    def __init__(
        self,
        channel: str,
        clock: Callable[[], float],
        max_pending: int = DEFAULT_MAX_PENDING,
        secret: str | None = None,
    ) -> None:
        self.channel = channel
        self._clock = clock
        self.max_pending = max_pending
        # With a secret, a client must ask for the path /SECRET (python-can's remote
        # interface sends its channel URL's path: ws://127.0.0.1:PORT/SECRET).
        self._secret_path = None if secret is None else f"/{secret}".encode()
        self.clients: dict[int, Client] = {}
        self._next_id = 1
        self.frames_relayed = 0
        self.refused = 0  # upgrades refused: no secret, a browser's origin, bad requests
        self.client_errors = 0  # clients closed because their bytes broke the relay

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
        except Exception as exc:  # one client's bytes never stop the bus
            # A bug this client's input reached: it loses its connection, the bus and
            # every other client go on, and the log says what to fix.
            self.client_errors += 1
            client.malformed += 1
            log.exception("client %d: closing after an internal error", client.cid)
            client.inbound.clear()
            self._close(client, 1011, f"internal error: {type(exc).__name__}")
        if len(client.outbound) > self.max_pending + MAX_CONTROL_MESSAGE:
            # Replies to a client that sends and never reads (pongs, error events):
            # bounded like the frames relayed to it.
            client.malformed += 1
            client.outbound.clear()
            self._close(client, 1008, "sends without reading its replies")

    def take_output(self, cid: int) -> bytearray:
        """The client's pending bytes; call :meth:`sent` with how many left the socket."""
        return self.clients[cid].outbound

    def sent(self, cid: int, n: int) -> None:
        del self.clients[cid].outbound[:n]

    def finished(self, cid: int) -> bool:
        """Closed, and everything for it is out (or it has not read it in
        ``CLOSE_GRACE_S``): the socket can go."""
        client = self.clients[cid]
        if client.phase is not Phase.CLOSED:
            return False
        return not client.outbound or (
            client.closed_at is not None and self._clock() - client.closed_at > CLOSE_GRACE_S
        )

    # --- protocol -------------------------------------------------------------
    def _handshake(self, client: Client) -> None:
        end = client.inbound.find(b"\r\n\r\n")
        if end < 0:
            if len(client.inbound) > MAX_HTTP_REQUEST:
                raise ProtocolError("HTTP request headers too long")
            return
        request = bytes(client.inbound[:end]).decode("latin-1")
        del client.inbound[: end + 4]
        lines = request.split("\r\n")
        headers = {}
        for line in lines[1:]:
            name, _, value = line.partition(":")
            headers[name.strip().lower()] = value.strip()
        request_line = lines[0].split(" ")
        if (
            request_line[0] != "GET"
            or len(request_line) != 3
            or headers.get("upgrade", "").lower() != "websocket"
            or "sec-websocket-key" not in headers
        ):
            self._refuse(client, b"404 Not Found", "not a WebSocket upgrade")
            return
        if "origin" in headers:
            # Browsers send Origin on every WebSocket upgrade and python-can never
            # does: a web page must not reach the motors through a local browser.
            self._refuse(client, b"403 Forbidden", f"browser origin {headers['origin']!r}")
            return
        path = request_line[1].encode("latin-1")
        if self._secret_path is not None and not hmac.compare_digest(path, self._secret_path):
            self._refuse(client, b"403 Forbidden", "wrong or missing bus secret")
            return
        try:
            accept = accept_key(headers["sec-websocket-key"])
        except ProtocolError as exc:
            self._refuse(client, b"400 Bad Request", str(exc))
            return
        offered = [
            p.strip() for p in headers.get("sec-websocket-protocol", JSON_PROTOCOL).split(",")
        ]
        client.protocol = BINARY_PROTOCOL if BINARY_PROTOCOL in offered else JSON_PROTOCOL
        client.outbound += (
            "HTTP/1.1 101 Switching Protocols\r\nUpgrade: WebSocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Accept: {accept}\r\n"
            f"Sec-WebSocket-Protocol: {client.protocol}\r\n\r\n"
        ).encode("latin-1")
        client.phase = Phase.HANDSHAKEN

    def _refuse(self, client: Client, status: bytes, reason: str) -> None:
        self.refused += 1
        client.outbound += (
            b"HTTP/1.1 " + status + b"\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
        )
        client.phase = Phase.CLOSED
        client.closed_at = self._clock()
        client.close_reason = reason
        log.warning("client %d refused: %s", client.cid, reason)

    def _on_message(self, client: Client, opcode: int, payload: bytes) -> None:
        if opcode == OP_BINARY:
            if client.phase is not Phase.OPEN:
                raise ProtocolError("CAN frame before the bus request")
            try:
                frame = decode_can_binary(payload)
            except CanProtocolError as exc:
                client.malformed += 1
                if client.malformed <= 5 or client.malformed % 1000 == 0:  # a flood stays quiet
                    log.warning(
                        "client %d: dropped malformed frame (%d so far): %s",
                        client.cid,
                        client.malformed,
                        exc,
                    )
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
        except (ValueError, RecursionError) as exc:
            event = exc
        if not isinstance(event, dict) or not isinstance(event.get("type"), str):
            client.malformed += 1
            client.outbound += _event("error", "not an event: a JSON object with a 'type'")
            return
        kind = event["type"]
        if client.phase is Phase.HANDSHAKEN:
            if kind != "bus_request":
                raise ProtocolError(f"expected a bus_request, got {kind[:40]!r}")
            request = event.get("payload")
            config = request.get("config") if isinstance(request, dict) else None
            if not isinstance(config, dict):
                config = {}
            client.receive_own = config.get("receive_own_messages") is True
            client.phase = Phase.OPEN
            client.outbound += _event("bus_response", {"channel_info": self.channel_info})
            return
        if kind == "message":
            try:
                frame = frame_from_json(event.get("payload"))
            except CanProtocolError as exc:
                client.malformed += 1
                client.outbound += _event("error", f"bad message: {exc}")
                return
            self._relay(client, frame)
        else:
            # periodic_start/stop: the relay keeps no timers; a client that needs
            # periodic frames sends them itself.
            client.outbound += _event("error", f"{kind[:40]!r} is not supported by this relay")

    def _relay(self, sender: Client, frame: CanFrame) -> None:
        sender.frames_in += 1
        self.frames_relayed += 1
        stamped = CanFrame(self._clock(), frame.arbitration_id, frame.dlc, frame.flags, frame.data)
        encoded: dict[str, bytes] = {}
        for client in self.clients.values():
            if client.phase is not Phase.OPEN or (client is sender and not client.receive_own):
                continue
            wire = encoded.get(client.protocol)
            if wire is None:
                wire = (
                    encode_ws_frame(OP_BINARY, encode_can_binary(stamped))
                    if client.protocol == BINARY_PROTOCOL
                    else _event("message", frame_to_json(stamped))
                )
                encoded[client.protocol] = wire
            if len(client.outbound) + len(wire) > self.max_pending:
                client.dropped += 1
                continue
            client.outbound += wire
            client.frames_out += 1

    def _close(self, client: Client, status: int, reason: str) -> None:
        if client.phase is Phase.CLOSED:
            return
        client.outbound += encode_ws_frame(
            OP_CLOSE, struct.pack(">H", status) + reason.encode()[:120]
        )
        client.phase = Phase.CLOSED
        client.closed_at = self._clock()
        client.close_reason = reason
