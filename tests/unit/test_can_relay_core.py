"""The CAN relay's sans-I/O core: WebSocket framing, the remote protocol, routing."""

from __future__ import annotations

import json
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from deploy.can_relay.core import (
    BINARY_PROTOCOL,
    JSON_PROTOCOL,
    OP_BINARY,
    OP_CLOSE,
    OP_PING,
    OP_PONG,
    OP_TEXT,
    CanFrame,
    Phase,
    RelayCore,
    accept_key,
    decode_can_binary,
    encode_can_binary,
    encode_ws_frame,
    parse_ws_frames,
    unmask,
)

MASK = b"\x37\xfa\x21\x3d"


def upgrade(protocols: str = f"{BINARY_PROTOCOL},{JSON_PROTOCOL}") -> bytes:
    return (
        "GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: WebSocket\r\nConnection: Upgrade\r\n"
        "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
        f"Sec-WebSocket-Protocol: {protocols}\r\n\r\n"
    ).encode()


def client_text(event: dict) -> bytes:
    return encode_ws_frame(OP_TEXT, json.dumps(event).encode(), MASK)


def client_frame(arbitration_id: int, data: bytes, timestamp: float = 0.0) -> bytes:
    frame = CanFrame(timestamp, arbitration_id, len(data), 0, data)
    return encode_ws_frame(OP_BINARY, encode_can_binary(frame), MASK)


def server_frames(core: RelayCore, cid: int) -> list[tuple[int, bytes]]:
    """Parse (and consume) a client's output as the client would; server frames are unmasked."""
    out = core.take_output(cid)
    frames = []
    while out:
        assert out[1] & 0x80 == 0, "server frames must not be masked"
        n = out[1] & 0x7F
        head = 2 if n <= 125 else 4
        if n == 126:
            (n,) = struct.unpack_from(">H", out, 2)
        frames.append((out[0] & 0x0F, bytes(out[head : head + n])))
        core.sent(cid, head + n)
    return frames


def open_client(
    core: RelayCore,
    receive_own: bool = False,
    protocols: str = f"{BINARY_PROTOCOL},{JSON_PROTOCOL}",
) -> int:
    cid = core.connect()
    core.receive(cid, upgrade(protocols))
    response = bytes(core.take_output(cid))
    assert response.startswith(b"HTTP/1.1 101 ")
    assert f"Sec-WebSocket-Accept: {accept_key('dGhlIHNhbXBsZSBub25jZQ==')}".encode() in response
    core.sent(cid, len(response))
    core.receive(
        cid,
        client_text(
            {"type": "bus_request", "payload": {"config": {"receive_own_messages": receive_own}}}
        ),
    )
    [(opcode, payload)] = server_frames(core, cid)
    assert opcode == OP_TEXT and json.loads(payload)["type"] == "bus_response"
    return cid


def test_accept_key_is_the_rfc_6455_example() -> None:
    from can_remote.websocket import get_accept_key

    assert accept_key("dGhlIHNhbXBsZSBub25jZQ==") == "s3pPLMBiTxaQ9kYGzzhZRbK+xOo="
    assert accept_key("x3JJHMbDL1EzLkh9GBhXDw==") == get_accept_key("x3JJHMbDL1EzLkh9GBhXDw==")


@given(st.binary(max_size=300), st.binary(min_size=4, max_size=4))
def test_unmask_is_an_involution_and_matches_the_byte_loop(payload: bytes, mask: bytes) -> None:
    expected = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
    assert unmask(payload, mask) == expected
    assert unmask(expected, mask) == payload


@given(
    st.lists(
        st.tuples(st.sampled_from([OP_BINARY, OP_TEXT, OP_PING]), st.binary(max_size=400)),
        max_size=12,
    ),
    st.lists(st.integers(1, 97), min_size=1, max_size=40),
)
def test_frames_parse_identically_however_the_stream_is_cut(messages, cuts) -> None:
    stream = b"".join(encode_ws_frame(op, data, MASK) for op, data in messages)
    buffer, parsed, i, k = bytearray(), [], 0, 0
    while i < len(stream):
        step = cuts[k % len(cuts)]
        buffer += stream[i : i + step]
        i += step
        k += 1
        parsed += parse_ws_frames(buffer)
    assert parsed == messages and not buffer


def test_frames_a_python_can_remote_client_never_sends_are_protocol_errors() -> None:
    from deploy.can_relay.core import ProtocolError

    with pytest.raises(ProtocolError, match="masked"):
        parse_ws_frames(bytearray(encode_ws_frame(OP_BINARY, b"\x01" * 20)))
    fragment = bytearray(encode_ws_frame(OP_BINARY, b"x", MASK))
    fragment[0] &= 0x7F
    with pytest.raises(ProtocolError, match="fragmented"):
        parse_ws_frames(fragment)


def test_a_frame_goes_to_every_other_client_stamped_with_the_relay_clock() -> None:
    core = RelayCore("exo", clock=lambda: 1234.5)
    a, b, c = open_client(core), open_client(core), open_client(core)
    core.receive(a, client_frame(0x001, bytes(range(8)), timestamp=1.0))
    assert server_frames(core, a) == []
    for cid in (b, c):
        [(opcode, payload)] = server_frames(core, cid)
        assert opcode == OP_BINARY
        assert decode_can_binary(payload) == CanFrame(1234.5, 0x001, 8, 0, bytes(range(8)))
    assert core.clients[a].frames_in == 1 and core.frames_relayed == 1


def test_receive_own_messages_echoes_to_the_sender_only_when_asked() -> None:
    core = RelayCore("exo", clock=lambda: 0.0)
    echoing, quiet = open_client(core, receive_own=True), open_client(core)
    core.receive(echoing, client_frame(0x100, b"\x01"))
    core.receive(quiet, client_frame(0x200, b"\x02"))
    assert [decode_can_binary(p).arbitration_id for _, p in server_frames(core, echoing)] == [
        0x100,
        0x200,
    ]
    assert [decode_can_binary(p).arbitration_id for _, p in server_frames(core, quiet)] == [0x100]


def test_json_protocol_clients_get_message_events() -> None:
    core = RelayCore("exo", clock=lambda: 7.0)
    binary, text = open_client(core), open_client(core, protocols=JSON_PROTOCOL)
    core.receive(binary, client_frame(0x0AB, b"\x05\x06"))
    [(opcode, payload)] = server_frames(core, text)
    event = json.loads(payload)
    assert opcode == OP_TEXT and event["type"] == "message"
    assert event["payload"]["arbitration_id"] == 0x0AB and event["payload"]["data"] == [5, 6]
    core.receive(text, client_text({"type": "message", "payload": event["payload"]}))
    [(_, back)] = server_frames(core, binary)
    assert decode_can_binary(back).data == b"\x05\x06"


def test_a_client_that_stops_reading_loses_frames_and_nobody_else_does() -> None:
    core = RelayCore("exo", clock=lambda: 0.0, max_pending=4096)
    sender, stalled, reader = open_client(core), open_client(core), open_client(core)
    for i in range(500):
        core.receive(sender, client_frame(0x001, struct.pack(">I", i)))
        server_frames(core, reader)  # this one keeps reading
    assert core.clients[reader].frames_out == 500 and core.clients[reader].dropped == 0
    assert len(core.take_output(stalled)) <= 4096
    assert core.clients[stalled].dropped == 500 - core.clients[stalled].frames_out > 0


def test_malformed_input_is_counted_and_never_relayed() -> None:
    core = RelayCore("exo", clock=lambda: 0.0)
    a, b = open_client(core), open_client(core)
    core.receive(a, encode_ws_frame(OP_BINARY, b"\x02" + bytes(20), MASK))  # not a CAN frame
    core.receive(a, encode_ws_frame(OP_BINARY, b"\x01" + bytes(14) + bytes(65), MASK))  # > 64 B
    core.receive(a, client_text({"type": "message", "payload": {"data": [1]}}))  # no id
    core.receive(a, encode_ws_frame(OP_TEXT, b"{not json", MASK))
    assert core.clients[a].malformed == 4
    assert server_frames(core, b) == []
    errors = [json.loads(p)["type"] for _, p in server_frames(core, a)]
    assert errors == ["error", "error"]  # the JSON faults are answered, as the stock server does


def test_frames_before_the_bus_request_close_the_connection() -> None:
    core = RelayCore("exo", clock=lambda: 0.0)
    cid = core.connect()
    core.receive(cid, upgrade())
    core.sent(cid, len(core.take_output(cid)))
    core.receive(cid, client_frame(0x001, b"\x00"))
    [(opcode, payload)] = server_frames(core, cid)
    assert opcode == OP_CLOSE and struct.unpack_from(">H", payload)[0] == 1002
    assert core.finished(cid)


def test_ping_close_and_plain_http() -> None:
    core = RelayCore("exo", clock=lambda: 0.0)
    cid = open_client(core)
    core.receive(cid, encode_ws_frame(OP_PING, b"hi", MASK))
    assert server_frames(core, cid) == [(OP_PONG, b"hi")]
    core.receive(cid, encode_ws_frame(OP_CLOSE, struct.pack(">H", 1000), MASK))
    [(opcode, _)] = server_frames(core, cid)
    assert opcode == OP_CLOSE and core.finished(cid)
    browser = core.connect()
    core.receive(browser, b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
    assert bytes(core.take_output(browser)).startswith(b"HTTP/1.1 404")
    assert core.clients[browser].phase is Phase.CLOSED
