"""The exo-loopback bus: real UDP sockets on 127.0.0.1 between clients of one channel."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from exolink.can_loopback import (
    BRS,
    EXTENDED,
    FD,
    HEADER,
    MAGIC,
    MAX_FRAMES_PER_DATAGRAM,
    REMOTE,
    LoopbackBus,
    MalformedDatagram,
    channel_directory,
    decode_datagram,
    decode_frame,
    encode_frame,
    live_clients,
    message_of,
    raw_of,
)


@pytest.fixture
def bus_dir(tmp_path):
    return str(tmp_path / "can")


def open_client(bus_dir: str, channel: str = "t", **kwargs) -> LoopbackBus:
    return LoopbackBus(channel=channel, directory=bus_dir, **kwargs)


def test_python_can_finds_the_interface_by_name(bus_dir):
    with can.Bus(interface="exo-loopback", channel="named", directory=bus_dir) as bus:
        assert isinstance(bus, LoopbackBus)


def test_a_frame_reaches_every_other_client_with_its_fields(bus_dir):
    with open_client(bus_dir) as a, open_client(bus_dir) as b, open_client(bus_dir) as c:
        sent = can.Message(
            arbitration_id=0x123, data=[1, 2, 3, 4, 5, 6, 7, 8], is_extended_id=False
        )
        a.send(sent)
        for receiver in (b, c):
            got = receiver.recv(timeout=1.0)
            assert got is not None and got.arbitration_id == 0x123
            assert bytes(got.data) == bytes(range(1, 9)) and not got.is_extended_id
        assert a.recv(timeout=0.05) is None  # not its own, unless asked
        extended = can.Message(arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True)
        b.send(extended)
        got = a.recv(timeout=1.0)
        assert got.is_extended_id and got.arbitration_id == 0x1ABCDE and got.dlc == 1
        b.send(can.Message(arbitration_id=5, is_remote_frame=True, dlc=4, is_extended_id=False))
        got = a.recv(timeout=1.0)
        assert got.is_remote_frame and got.dlc == 4
        fd = can.Message(
            arbitration_id=7,
            data=bytes(range(64)),
            is_fd=True,
            bitrate_switch=True,
            is_extended_id=False,
        )
        b.send(fd)
        got = a.recv(timeout=1.0)
        assert got.is_fd and got.bitrate_switch and bytes(got.data) == bytes(range(64))


def test_frames_sent_together_arrive_in_order_in_one_datagram(bus_dir):
    with open_client(bus_dir) as a, open_client(bus_dir) as b:
        frames = [
            can.Message(arbitration_id=i, data=bytes([i] * 8), is_extended_id=False)
            for i in (1, 2, 3)
        ]
        a.send_frames(frames)
        got = [b.recv(timeout=1.0) for _ in frames]
        assert [m.arbitration_id for m in got] == [1, 2, 3]
        assert b.frames_lost == 0
        a.send(frames[0])
        assert b.recv(timeout=1.0).arbitration_id == 1 and b.frames_lost == 0
        with pytest.raises(can.CanOperationError):
            a.send_frames([])


def test_recv_pending_takes_what_arrived_in_order_up_to_the_limit_and_keeps_the_rest(bus_dir):
    with open_client(bus_dir) as a, open_client(bus_dir) as b:
        assert b.recv_pending(8) == []  # nothing yet, and no waiting
        a.send_frames(
            [can.Message(arbitration_id=i, data=bytes(8), is_extended_id=False) for i in (1, 2, 3)]
        )
        a.send(can.Message(arbitration_id=4, data=bytes(8), is_extended_id=False))
        time.sleep(0.05)
        assert [m.arbitration_id for m in b.recv_pending(3)] == [1, 2, 3]
        assert [m.arbitration_id for m in b.recv_pending(8)] == [4]
        b.set_filters([{"can_id": 2, "can_mask": 0x7FF}])
        a.send_frames(
            [can.Message(arbitration_id=i, data=bytes(8), is_extended_id=False) for i in (1, 2)]
        )
        time.sleep(0.05)
        assert [m.arbitration_id for m in b.recv_pending(8)] == [2]  # filters still apply


def test_raw_frames_are_the_messages_frames_without_the_messages(bus_dir):
    with open_client(bus_dir) as a, open_client(bus_dir) as b:
        assert b.recv_raw(8) == []  # nothing yet, and no waiting
        started = time.monotonic()
        assert b.recv_raw(8, timeout=0.05) == [] and time.monotonic() - started >= 0.04
        a.send_raw([(1, bytes(range(8))), (2, b"\x05\x06")])
        a.send_frames(
            [
                can.Message(arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True),
                can.Message(arbitration_id=5, is_remote_frame=True, dlc=4, is_extended_id=False),
                can.Message(
                    arbitration_id=7,
                    data=bytes(range(12)),
                    is_fd=True,
                    bitrate_switch=True,
                    is_extended_id=False,
                ),
            ]
        )
        frames = b.recv_raw(16, timeout=1.0)
        while len(frames) < 5:
            frames += b.recv_raw(16, timeout=1.0)
        assert [(f[0], f[1], f[2]) for f in frames] == [
            (1, 0, bytes(range(8))),
            (2, 0, b"\x05\x06"),
            (0x1ABCDE, EXTENDED, b"\x01"),
            (5, REMOTE | 4 << 8, b""),
            (7, FD | BRS, bytes(range(12))),
        ]
        assert frames[0][3] == frames[1][3] and abs(frames[0][3] - time.time()) < 5
        # Round trip through a Message, for the tools and the logs.
        for frame in frames:
            assert raw_of(message_of(frame)) == frame
        assert message_of(frames[3]).dlc == 4 and message_of(frames[3]).is_remote_frame
        assert b.frames_lost == 0
        with pytest.raises(can.CanOperationError):
            a.send_raw([(0x800, bytes(8))])  # not a standard id
        with pytest.raises(can.CanOperationError):
            a.send_raw([])


def test_raw_receive_keeps_what_is_over_its_limit_for_any_reader(bus_dir):
    with open_client(bus_dir) as a, open_client(bus_dir) as b:
        a.send_raw([(i, bytes([i] * 8)) for i in range(1, 6)])
        assert [f[0] for f in b.recv_raw(2, timeout=1.0)] == [1, 2]
        assert b.recv(timeout=0.1).arbitration_id == 3  # the rest wait, in order
        assert [m.arbitration_id for m in b.recv_pending(8)] == [4, 5]
        a.send_raw([(9, bytes(8))])
        b.recv(timeout=1.0)
        b.set_filters([{"can_id": 2, "can_mask": 0x7FF}])
        a.send_raw([(1, bytes(8)), (2, bytes(8))])
        time.sleep(0.05)
        assert [f[0] for f in b.recv_raw(8)] == [2]  # filters apply to raw frames too


@contextlib.contextmanager
def registered_socket(bus_dir: str, receiver: LoopbackBus):
    """A bare UDP socket registered on channel "t", and the receiver's address."""
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        raw.bind(("127.0.0.1", 0))
        (channel_directory("t", bus_dir) / str(raw.getsockname()[1])).write_text(str(os.getpid()))
        yield raw, ("127.0.0.1", receiver._port)
    finally:
        raw.close()


def test_raw_receive_counts_loss_and_garbage_as_the_message_path_does(bus_dir):
    with open_client(bus_dir) as receiver, registered_socket(bus_dir, receiver) as (raw, to):
        for seq in (1, 2, 5, 6):  # 3 and 4 never arrive
            raw.sendto(HEADER.pack(MAGIC, seq, 1.0, 1, 0, 8) + bytes(8), to)
        raw.sendto(HEADER.pack(MAGIC, 7, 1.0, 1, 0, 9) + bytes(9), to)  # dlc 9
        raw.sendto(b"XXXX" + bytes(30), to)
        time.sleep(0.05)
        frames = receiver.recv_raw(16, timeout=1.0)
        assert len(frames) == 4 and receiver.frames_lost == 2 and receiver.malformed == 2


def test_receive_own_messages(bus_dir):
    with open_client(bus_dir, receive_own_messages=True) as a:
        a.send(can.Message(arbitration_id=1, data=b"\x09", is_extended_id=False))
        got = a.recv(timeout=1.0)
        assert got is not None and bytes(got.data) == b"\x09"


def test_a_client_that_only_sends_reaches_a_later_newcomer(bus_dir):
    with open_client(bus_dir) as sender:
        sender.send(can.Message(arbitration_id=1, data=b"\x00", is_extended_id=False))
        with open_client(bus_dir) as late:
            # The sender never reads the newcomer's HELLO; it sees the directory change.
            for attempt in range(200):
                sender.send(
                    can.Message(arbitration_id=2, data=bytes([attempt % 256]), is_extended_id=False)
                )
                if late.recv(timeout=0.005) is not None:
                    break
            else:
                pytest.fail("the newcomer never received a frame")


def test_channels_are_separate(bus_dir):
    with open_client(bus_dir, "one") as a, open_client(bus_dir, "two") as b:
        a.send(can.Message(arbitration_id=1, data=b"\x01", is_extended_id=False))
        assert b.recv(timeout=0.05) is None


def test_a_receiver_that_falls_behind_counts_what_it_missed(bus_dir):
    with open_client(bus_dir) as receiver, registered_socket(bus_dir, receiver) as (raw, to):
        for seq in (1, 2, 5, 6):  # 3 and 4 never arrive
            raw.sendto(HEADER.pack(MAGIC, seq, 1.0, 1, 0, 1) + b"\x00", to)
        frames = [receiver.recv(timeout=1.0) for _ in range(4)]
        assert all(frame is not None for frame in frames)
        assert receiver.frames_lost == 2


def test_strangers_and_garbage_are_counted_and_dropped(bus_dir):
    with open_client(bus_dir) as receiver:
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            target = ("127.0.0.1", receiver._port)
            # Not registered on the channel: never delivered.
            stranger.sendto(HEADER.pack(MAGIC, 1, 1.0, 1, 0, 1) + b"\x00", target)
            assert receiver.recv(timeout=0.1) is None
            assert receiver.foreign == 1
            directory = channel_directory("t", bus_dir)
            (directory / str(stranger.getsockname()[1])).write_text(str(os.getpid()))
            for garbage in (
                b"",
                b"EXC1",
                b"XXXX" + bytes(30),
                HEADER.pack(MAGIC, 2, 1.0, 1, 0, 9) + bytes(9),  # dlc 9
                HEADER.pack(MAGIC, 3, 1.0, 0x800, 0, 0),  # 12-bit id
                HEADER.pack(MAGIC, 4, 1.0, 1, 0, 2) + b"\x00",  # short data
                HEADER.pack(MAGIC, 5, 1.0, 1, 0, 0) + b"\x01",
            ):  # a stray byte
                stranger.sendto(garbage, target)
            assert receiver.recv(timeout=0.1) is None
            assert receiver.malformed == 7
        finally:
            stranger.close()


def test_a_dead_client_is_pruned_and_a_live_one_listed(bus_dir):
    directory = channel_directory("t", bus_dir)
    with open_client(bus_dir) as live:
        dead = subprocess.run(
            [sys.executable, "-c", "import os; print(os.getpid())"],
            capture_output=True,
            text=True,
            check=True,
        )
        (directory / "1").write_text(dead.stdout.strip())
        assert live_clients("t", bus_dir) == [os.getpid()]
        live._rescan()
        assert not (directory / "1").exists()
    assert live_clients("t", bus_dir) == []  # shutdown removed its registration


def test_bad_channel_names_are_refused(bus_dir):
    for name in ("", "a/b", "ws://127.0.0.1:1/", "x" * 65):
        with pytest.raises(ValueError):
            channel_directory(name, bus_dir)


def test_a_frame_that_cannot_be_sent_raises_a_can_error(bus_dir):
    with open_client(bus_dir) as a, pytest.raises(can.CanOperationError):
        a.send(can.Message(arbitration_id=0x800, data=b"\x00", is_extended_id=False))


@given(st.binary(max_size=100))
def test_decode_takes_any_bytes_without_crashing(datagram):
    try:
        seq, message, code = decode_frame(datagram, "t")
    except MalformedDatagram:
        return
    assert 0 <= seq <= 0xFFFFFFFF
    if message is not None:
        assert message.dlc <= 64


@given(st.binary(max_size=400))
def test_a_datagram_of_any_bytes_decodes_or_is_malformed(datagram):
    try:
        records = decode_datagram(datagram, "t")
    except MalformedDatagram:
        return
    assert 1 <= len(records) <= MAX_FRAMES_PER_DATAGRAM


@given(st.integers(0, 0x7FF), st.binary(max_size=8), st.integers(0, 0xFFFFFFFF))
def test_encode_then_decode_is_identity(arbitration_id, data, seq):
    message = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
    got_seq, got, _ = decode_frame(encode_frame(message, seq, 12.5), "t")
    assert got_seq == seq and got.arbitration_id == arbitration_id
    assert bytes(got.data) == data and got.timestamp == 12.5
