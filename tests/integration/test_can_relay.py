"""The CAN relay as a real process, with python-can's own ``remote`` clients on loopback."""

from __future__ import annotations

import signal
import socket
import subprocess
import time
from collections.abc import Iterator

import can
import pytest

from exolink.can_bus import remote_channel_url, remote_server_command
from tests.conftest import connect_remote_bus, free_port

pytestmark = pytest.mark.integration


@pytest.fixture
def relay() -> Iterator[tuple[str, subprocess.Popen]]:
    port = free_port()
    server = subprocess.Popen(
        remote_server_command(port, "test", "exo-relay"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        url = remote_channel_url(port)
        connect_remote_bus(url).shutdown()
        yield url, server
    finally:
        if server.poll() is None:
            server.kill()
        server.wait(timeout=5)


def _message(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def test_python_can_clients_exchange_frames_in_order_through_the_relay(relay) -> None:
    url, _ = relay
    a, b = connect_remote_bus(url), connect_remote_bus(url)
    c = connect_remote_bus(url, receive_own_messages=True)
    try:
        sent = [_message(0x001, i.to_bytes(2, "big") + bytes(6)) for i in range(300)]
        before = time.time()
        for msg in sent:
            a.send(msg)
        for reader in (b, c):
            got = [reader.recv(2.0) for _ in sent]
            assert all(m is not None for m in got)
            assert [bytes(m.data) for m in got] == [bytes(m.data) for m in sent]
            assert all(before <= m.timestamp <= time.time() for m in got)
        assert a.recv(0.2) is None  # a did not ask for its own frames
        c.send(_message(0x101, b"\x01\x02\x03"))
        assert bytes(a.recv(2.0).data) == b"\x01\x02\x03"
        assert bytes(c.recv(2.0).data) == b"\x01\x02\x03"  # c did
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_a_client_that_stops_reading_slows_nobody() -> None:
    port = free_port()
    server = subprocess.Popen(
        [*remote_server_command(port, "test", "exo-relay"), "--max-pending", "16384"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    url = remote_channel_url(port)
    sender, reader, stalled = (connect_remote_bus(url) for _ in range(3))
    try:
        # The stalled client never reads: its socket fills, then its 16 KiB buffer.
        n = 100_000
        for i in range(n):
            sender.send(_message(0x001, i.to_bytes(4, "big")))
            if i % 100 == 99:
                got = [reader.recv(2.0) for _ in range(100)]
                assert all(m is not None for m in got), f"reader starved at frame {i}"
                assert int.from_bytes(got[-1].data, "big") == i
    finally:
        for bus in (sender, reader, stalled):
            bus.shutdown()
        server.send_signal(signal.SIGINT)
        out, _ = server.communicate(timeout=10)
    # Who lost what is in the relay's log; the reader lost nothing. (Kernel socket
    # buffers took this much for the stalled one; the drop itself is a core test.)
    reader_line = next(line for line in out.splitlines() if f"0 frames in, {n} out" in line)
    assert " 0 dropped" in reader_line, out


def test_sigint_stops_the_relay_cleanly_and_it_says_what_it_relayed(relay) -> None:
    url, server = relay
    a, b = connect_remote_bus(url), connect_remote_bus(url)
    a.send(_message(0x002, b"\xff"))
    assert b.recv(2.0) is not None
    a.shutdown()
    b.shutdown()
    server.send_signal(signal.SIGINT)
    out, _ = server.communicate(timeout=5)
    assert server.returncode == 0, out
    assert "CAN relay stopped after 1 frames" in out


def test_a_busy_port_is_a_clear_error() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = subprocess.run(
            remote_server_command(port, "x", "exo-relay"),
            capture_output=True,
            text=True,
            timeout=20,
        )
    assert result.returncode == 1
    assert f"cannot listen on 127.0.0.1:{port}" in result.stderr
