"""The CAN relay under hostile input: no byte sequence, client or origin stops the bus."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deploy.can_relay.core import (
    CLOSE_GRACE_S,
    OP_BINARY,
    OP_TEXT,
    Phase,
    RelayCore,
    encode_ws_frame,
    frame_from_json,
)
from exolink.errors import CanProtocolError
from tests.unit.test_can_relay_core import (
    MASK,
    client_frame,
    open_client,
    server_frames,
    upgrade,
)


def _request(path: str = "/", key: str = "dGhlIHNhbXBsZSBub25jZQ==", extra: str = "") -> bytes:
    return (
        f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n{extra}\r\n"
    ).encode()


def _status(core: RelayCore, cid: int) -> bytes:
    return bytes(core.take_output(cid)).split(b"\r\n", 1)[0]


def _bus_still_works(core: RelayCore) -> None:
    a, b = open_client(core), open_client(core)
    core.receive(a, client_frame(0x01, b"\x7f" * 8))
    [(opcode, _)] = server_frames(core, b)
    assert opcode == OP_BINARY


@pytest.mark.parametrize(
    "key", ["dGhlIHNhbXBsZSBub25jZQ==\u00e9", "ünïcode", "not base64!", "AAAA", ""]
)
def test_a_bad_websocket_key_is_refused_and_the_bus_goes_on(key: str) -> None:
    # The issue's reproduction: a non-ASCII key raised UnicodeEncodeError out of serve().
    core = RelayCore("exo", clock=lambda: 0.0)
    cid = core.connect()
    core.receive(cid, _request(key=key))
    assert _status(core, cid) in (b"HTTP/1.1 400 Bad Request", b"HTTP/1.1 404 Not Found")
    assert core.clients[cid].phase is Phase.CLOSED
    _bus_still_works(core)


def test_a_browser_origin_is_refused() -> None:
    core = RelayCore("exo", clock=lambda: 0.0)
    cid = core.connect()
    core.receive(cid, _request(extra="Origin: http://evil.example\r\n"))
    assert _status(core, cid) == b"HTTP/1.1 403 Forbidden"
    assert "browser origin" in core.clients[cid].close_reason
    assert core.refused == 1


def test_with_a_secret_only_its_path_opens_the_bus() -> None:
    core = RelayCore("exo", clock=lambda: 0.0, secret="s3cret-token")
    for path in ("/", "/wrong", "/s3cret-toke", "/s3cret-token/x"):
        cid = core.connect()
        core.receive(cid, _request(path=path))
        assert _status(core, cid) == b"HTTP/1.1 403 Forbidden", path
        assert core.clients[cid].close_reason == "wrong or missing bus secret"
    cid = core.connect()
    core.receive(cid, _request(path="/s3cret-token"))
    assert _status(core, cid) == b"HTTP/1.1 101 Switching Protocols"


@pytest.mark.parametrize(
    "event",
    [
        "just a string",
        [1, 2, 3],
        42,
        None,
        {"type": 7},
        {"no": "type"},
        {"type": "bus_request", "payload": "x"},
        {"type": "bus_request", "payload": {"config": []}},
    ],
)
def test_a_malformed_bus_request_never_raises(event: object) -> None:
    core = RelayCore("exo", clock=lambda: 0.0)
    cid = core.connect()
    core.receive(cid, upgrade())
    core.sent(cid, len(core.take_output(cid)))
    core.receive(cid, encode_ws_frame(OP_TEXT, json.dumps(event).encode(), MASK))
    assert core.client_errors == 0
    _bus_still_works(core)


@pytest.mark.parametrize(
    "payload, reason",
    [
        ("x", "object"),
        ([1], "object"),
        ({"arbitration_id": float("inf")}, "not a CAN id"),
        ({"arbitration_id": "1"}, "not a CAN id"),
        ({"arbitration_id": True}, "not a CAN id"),
        ({"arbitration_id": -1}, "not a CAN id"),
        ({"arbitration_id": 2**40}, "not a CAN id"),
        ({"arbitration_id": 1, "data": "abc"}, "list"),
        ({"arbitration_id": 1, "data": [256]}, "list"),
        ({"arbitration_id": 1, "data": [1.5]}, "list"),
        ({"arbitration_id": 1, "data": [0] * 65}, "list"),
        ({"arbitration_id": 1, "dlc": 99}, "dlc"),
        ({"arbitration_id": 1, "timestamp": float("nan")}, "finite"),
        ({"arbitration_id": 1, "timestamp": "now"}, "finite"),
        ({"arbitration_id": 0x800, "is_extended_id": False}, "11 bits"),
    ],
)
def test_a_json_frame_is_checked_field_by_field(payload: object, reason: str) -> None:
    with pytest.raises(CanProtocolError, match=reason):
        frame_from_json(payload)


def test_json_messages_with_every_bad_field_leave_the_bus_working() -> None:
    core = RelayCore("exo", clock=lambda: 0.0)
    sender = open_client(core)
    for payload in ({"arbitration_id": float("inf")}, {"arbitration_id": 1, "data": {}}):
        text = json.dumps({"type": "message", "payload": payload})  # inf → Infinity
        core.receive(sender, encode_ws_frame(OP_TEXT, text.encode(), MASK))
    assert core.client_errors == 0
    assert core.clients[sender].phase is Phase.OPEN
    _bus_still_works(core)


def test_a_client_that_sends_without_reading_is_closed_and_then_dropped() -> None:
    now = [0.0]
    core = RelayCore("exo", clock=lambda: now[0], max_pending=4096)
    cid = open_client(core)
    ping = encode_ws_frame(0x9, b"p" * 100, MASK)
    for _ in range(2000):
        core.receive(cid, ping)
        if core.clients[cid].phase is Phase.CLOSED:
            break
    assert core.clients[cid].close_reason == "sends without reading its replies"
    assert not core.finished(cid)  # its close frame waits to be read...
    now[0] += CLOSE_GRACE_S + 0.1
    assert core.finished(cid)  # ...but not for ever


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=200), max_size=8), st.booleans())
def test_any_bytes_from_any_client_never_raise_and_never_stop_the_bus(chunks, handshake_first):
    core = RelayCore("exo", clock=lambda: 0.0)
    cid = open_client(core) if handshake_first else core.connect()
    for chunk in chunks:
        core.receive(cid, chunk)
    # Structure-aware too: the same bytes as masked WebSocket messages of every kind.
    for chunk in chunks:
        for opcode in (OP_TEXT, OP_BINARY, 0x3, 0x9, 0xA, 0x8):
            if core.clients[cid].phase is Phase.CLOSED:
                break
            core.receive(cid, encode_ws_frame(opcode, chunk, MASK))
    assert core.client_errors == 0
    _bus_still_works(core)
