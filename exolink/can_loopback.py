"""``exo-loopback``: a serverless CAN bus between the processes of one machine.

A python-can interface plug-in (entry point ``can.interface``), so every python-can
tool works with it unchanged: ``python -m can.logger -i exo-loopback -c exo``.

Every client is one UDP socket bound to 127.0.0.1 on a port of its own. The clients of
a channel find each other through a directory holding one file per client, named by
its port (``{EXO_CAN_DIR or /tmp/exo-can-UID}/{network namespace}/{channel}/{port}``).
A frame is sent as one datagram to every other client; there is no server process and
no hop in between. A new client announces itself with a HELLO datagram to the clients
it finds, so no one misses it however the start-ups interleave, and a leaving one
says BYE; a client that died is pruned by its pid on the next periodic rescan.

Like a real CAN bus, a sender never waits for a slow receiver: a receiver that does not
read loses frames in its own queue, and the loss is counted rather than silent. Every
datagram carries its sender's sequence number, so each receiver counts the frames it
missed from each sender (``frames_lost``), plus what its kernel queue dropped
(``rx_queue_drops``, the socket's drop count in ``/proc/net/udp``). Frames are stamped
with their send time, which on loopback is when they were on the bus.

Datagram layout (little-endian): one or more records ``magic:4s seq:u32 timestamp:f64
id:u32 flags:u8 dlc:u8`` each followed by its ``dlc`` data bytes (frames sent together
with ``send_frames`` share a datagram). Anything else is counted as malformed and dropped.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import logging
import math
import os
import re
import select
import socket
import struct
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import can
from can import BusABC, Message

from exolink.can_codec import BRS, ERROR, ESI, EXTENDED, FD, REMOTE, RawFrame

log = logging.getLogger(__name__)

INTERFACE_NAME = "exo-loopback"
MAGIC = b"EXC1"
HEADER = struct.Struct("<4sIdIBB")
_CLASSIC8 = struct.Struct("<4sIdIBB8s")
# Flag bits of the header: those of a raw frame (exolink.can_codec).
CONTROL = 0x80  # not a frame: HELLO (dlc 0) or BYE (dlc 1)
_FRAME_FLAGS = EXTENDED | REMOTE | ERROR | FD | BRS | ESI
_FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))
_HELLO, _BYE = 0, 1
# What a receiver that falls behind can hold before it loses frames: about 10 s of the
# stack's bilateral traffic (3 000 datagrams/s of ~1 kB of kernel memory each), so a
# logger or recorder starved for seconds on a full machine catches up instead. Memory
# is taken only while it is behind. The kernel clamps it to net.core.rmem_max unless
# the process may force it (CAP_NET_ADMIN); on this project's machines that clamp gives
# 8 MB, under 3 s.
RECEIVE_BUFFER_BYTES = 32 * 1024 * 1024
RESCAN_PERIOD_S = 1.0
RECENT_CHANGE_NS = 50_000_000
DIRECTORY_CHECK_PERIOD_S = 0.001
# A client that keeps reading hears a newcomer's HELLO itself; the directory check is
# then only the backstop for a lost HELLO, and a stat per tick would cost 5 % of a
# 1 kHz loop's CPU (docs/performance.md).
READING_CHECK_PERIOD_S = 0.05
READING_WINDOW_S = 0.1
_CHANNEL_NAME = re.compile(r"[A-Za-z0-9_.-]{1,64}")
# Frames sent together (``send_frames``: a command per leg, a reply with its sensor
# frame) share one datagram: one system call and one wake-up of each receiver.
MAX_FRAMES_PER_DATAGRAM = 16
_MAX_DATAGRAM = MAX_FRAMES_PER_DATAGRAM * (HEADER.size + 64)


def channel_directory(channel: str, base: str | os.PathLike[str] | None = None) -> Path:
    """Where the clients of ``channel`` register; per network namespace, because
    127.0.0.1 in one namespace is not 127.0.0.1 in another."""
    if not isinstance(channel, str) or not _CHANNEL_NAME.fullmatch(channel):
        raise ValueError(
            f"exo-loopback channel must be 1-64 characters of A-Z a-z 0-9 _ . -, got {channel!r}"
        )
    root = Path(
        base
        or os.environ.get("EXO_CAN_DIR")
        or Path(tempfile.gettempdir()) / f"exo-can-{os.getuid()}"
    )
    try:
        namespace = str(os.stat("/proc/self/ns/net").st_ino)
    except OSError:
        namespace = "host"
    return root / namespace / channel


def live_clients(channel: str, base: str | os.PathLike[str] | None = None) -> list[int]:
    """The pids of the processes that are clients of ``channel`` now."""
    directory = channel_directory(channel, base)
    pids = []
    try:
        entries = sorted(os.listdir(directory))
    except OSError:
        return []
    for name in entries:
        if not name.isdigit():
            continue
        pid = _live_pid(directory / name)
        if pid is not None:
            pids.append(pid)
    return pids


def _live_pid(registration: Path) -> int | None:
    """The pid a registration file names, if that process is alive."""
    try:
        pid = int(registration.read_text() or "0")
    except (OSError, ValueError):
        return None
    return pid if pid > 0 and _pid_alive(pid) else None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def encode_frame(msg: Message, seq: int, timestamp: float) -> bytes:
    flags = (
        (EXTENDED if msg.is_extended_id else 0)
        | (REMOTE if msg.is_remote_frame else 0)
        | (ERROR if msg.is_error_frame else 0)
        | (FD if msg.is_fd else 0)
        | (BRS if msg.bitrate_switch else 0)
        | (ESI if msg.error_state_indicator else 0)
    )
    data = bytes(msg.data or b"")
    dlc = msg.dlc if msg.is_remote_frame else len(data)
    if not (msg.is_fd and dlc in _FD_LENGTHS or dlc <= 8):
        raise ValueError(f"CAN frame of {dlc} bytes does not fit{' CAN FD' if msg.is_fd else ''}")
    limit = 0x1FFFFFFF if msg.is_extended_id else 0x7FF
    if not 0 <= msg.arbitration_id <= limit:
        raise ValueError(f"arbitration id {msg.arbitration_id:#x} out of range")
    payload = b"" if msg.is_remote_frame else data
    return HEADER.pack(MAGIC, seq & 0xFFFFFFFF, timestamp, msg.arbitration_id, flags, dlc) + payload


class MalformedDatagram(ValueError):
    """A datagram on the channel that is not a frame of this bus."""


def decode_frame(datagram: bytes, channel: str) -> tuple[int, Message | None, int]:
    """One record alone: (sequence, message or None for a control record, control code)."""
    records = decode_datagram(datagram, channel)
    if len(records) != 1:
        raise MalformedDatagram(f"{len(records)} records, expected one")
    return records[0]


def _decode_classic8(datagram: bytes, channel: str) -> list[tuple[int, Message | None, int]] | None:
    """The stack's own traffic (classic 8-byte data frames, standard ids) in one pass, or
    None when any record is something else (then the general decoder judges it)."""
    records = _decode_classic8_raw(datagram)
    return (
        None
        if records is None
        else [(seq, message_of(frame, channel), 0) for seq, frame in records]
    )


_INF = float("inf")

# A frame without a python-can Message around it, for the stack's own 1 kHz loops:
# (arbitration id, flags, data, bus time stamp); flags are the header's EXTENDED, REMOTE,
# ERROR, FD, BRS and ESI bits, 0 for a classic data frame with a standard id (a remote
# frame, which has no data, carries its dlc in bits 8-15). A Message costs its maker
# several µs, four times per control tick (docs/performance.md).


def raw_of(msg: Message) -> RawFrame:
    """The RawFrame of a python-can Message."""
    flags = (
        (EXTENDED if msg.is_extended_id else 0)
        | (REMOTE if msg.is_remote_frame else 0)
        | (ERROR if msg.is_error_frame else 0)
        | (FD if msg.is_fd else 0)
        | (BRS if msg.bitrate_switch else 0)
        | (ESI if msg.error_state_indicator else 0)
    )
    if msg.is_remote_frame:
        return (msg.arbitration_id, flags | msg.dlc << 8, b"", msg.timestamp)
    return (msg.arbitration_id, flags, bytes(msg.data or b""), msg.timestamp)


def message_of(frame: RawFrame, channel: str | None = None) -> Message:
    """The python-can Message of a RawFrame."""
    arbitration_id, flags, data, timestamp = frame
    return Message(
        timestamp=timestamp,
        arbitration_id=arbitration_id,
        is_extended_id=bool(flags & EXTENDED),
        is_remote_frame=bool(flags & REMOTE),
        is_error_frame=bool(flags & ERROR),
        is_fd=bool(flags & FD),
        bitrate_switch=bool(flags & BRS),
        error_state_indicator=bool(flags & ESI),
        dlc=flags >> 8 if flags & REMOTE else len(data),
        data=data,
        channel=channel,
        is_rx=True,
        check=False,
    )


def recv_raw_via_messages(
    bus: BusABC, limit: int, timeout: float, pending: Callable[[int], list[Message]]
) -> list[RawFrame]:
    """``recv_raw`` through python-can Messages, for a bus (or filters) without a raw
    path: the first frame by ``bus.recv`` within ``timeout``, the rest by ``pending``."""
    first = bus.recv(timeout=timeout) if timeout > 0 else None
    if first is None and timeout > 0:
        return []
    rest = pending(limit - 1 if first is not None else limit)
    return [raw_of(m) for m in ([first] if first is not None else []) + rest]


def _decode_classic8_raw(datagram: bytes) -> list[tuple[int, RawFrame]] | None:
    """The stack's own traffic (classic 8-byte data frames, standard ids) as (sequence,
    RawFrame) per record, or None when any record is something else."""
    size = len(datagram)
    if not size or size % _CLASSIC8.size or size > MAX_FRAMES_PER_DATAGRAM * _CLASSIC8.size:
        return None
    records: list[tuple[int, RawFrame]] = []
    for magic, seq, timestamp, arbitration_id, flags, dlc, body in _CLASSIC8.iter_unpack(datagram):
        if (
            magic != MAGIC
            or flags
            or dlc != 8
            or arbitration_id > 0x7FF
            or not -_INF < timestamp < _INF
        ):
            return None
        records.append((seq, (arbitration_id, 0, body, timestamp)))
    return records


def decode_datagram(datagram: bytes, channel: str) -> list[tuple[int, Message | None, int]]:
    """Every record of a datagram, in order; any bad record makes all of it malformed."""
    fast = _decode_classic8(datagram, channel)
    if fast is not None:
        return fast
    records = []
    offset = 0
    size = len(datagram)
    if size == 0:
        raise MalformedDatagram("empty datagram")
    while offset < size:
        if len(records) >= MAX_FRAMES_PER_DATAGRAM:
            raise MalformedDatagram(f"more than {MAX_FRAMES_PER_DATAGRAM} records")
        if size - offset < HEADER.size:
            raise MalformedDatagram(f"{size - offset} bytes left, shorter than a header")
        magic, seq, timestamp, arbitration_id, flags, dlc = HEADER.unpack_from(datagram, offset)
        offset += HEADER.size
        if magic != MAGIC:
            raise MalformedDatagram(f"bad magic {magic!r}")
        if flags & CONTROL:
            if dlc not in (_HELLO, _BYE) or flags != CONTROL or size != offset:
                raise MalformedDatagram("bad control datagram")
            records.append((seq, None, dlc))
            continue
        if flags & ~_FRAME_FLAGS:
            raise MalformedDatagram(f"unknown flags {flags:#x}")
        is_fd = bool(flags & FD)
        remote = bool(flags & REMOTE)
        if (dlc not in _FD_LENGTHS) if is_fd else dlc > 8:
            raise MalformedDatagram(f"dlc {dlc} is not a CAN{' FD' if is_fd else ''} length")
        length = 0 if remote else dlc
        if size - offset < length:
            raise MalformedDatagram(f"dlc {dlc} but {size - offset} data bytes")
        body = datagram[offset : offset + length]
        offset += length
        extended = bool(flags & EXTENDED)
        if arbitration_id > (0x1FFFFFFF if extended else 0x7FF):
            raise MalformedDatagram(f"arbitration id {arbitration_id:#x} out of range")
        if not timestamp == timestamp or timestamp in (float("inf"), float("-inf")):
            raise MalformedDatagram("timestamp is not finite")
        records.append(
            (
                seq,
                Message(
                    timestamp=timestamp,
                    arbitration_id=arbitration_id,
                    is_extended_id=extended,
                    is_remote_frame=remote,
                    is_error_frame=bool(flags & ERROR),
                    is_fd=is_fd,
                    bitrate_switch=bool(flags & BRS),
                    error_state_indicator=bool(flags & ESI),
                    dlc=dlc,
                    data=body,
                    channel=channel,
                    is_rx=True,
                    check=False,
                ),
                0,
            )
        )
    if len(records) > 1 and any(message is None for _, message, _ in records):
        raise MalformedDatagram("a control record shares a datagram with frames")
    return records


class LoopbackBus(BusABC):
    """One client of an ``exo-loopback`` channel (see the module docstring)."""

    def __init__(
        self,
        channel: Any = "exo",
        receive_own_messages: bool = False,
        directory: str | None = None,
        **kwargs: Any,
    ) -> None:
        channel = str(channel)
        self._directory = channel_directory(channel, directory)
        self._directory_str = str(self._directory)
        self.channel_info = f"exo-loopback channel {channel}"
        self._channel = channel
        self._receive_own = bool(receive_own_messages)
        self._sock: socket.socket | None = None
        self._registration: Path | None = None
        self._peers: tuple[tuple[str, int], ...] = ()
        self._peer_ports: frozenset[int] = frozenset()
        self._seq = 0
        self._last_seq: dict[int, int] = {}
        self._dirty = True
        self._dir_mtime = -1
        self._next_rescan = 0.0
        self._next_dir_check = 0.0
        self._pending: collections.deque[Message] = collections.deque()
        # Frames taken by recv_raw beyond its limit (recv() hands them out too).
        self._pending_raw: collections.deque[RawFrame] = collections.deque()
        self._last_read_s = -math.inf
        self.frames_lost = 0
        self.rx_queue_drops = 0
        self.send_drops = 0
        self.malformed = 0
        self.foreign = 0
        try:
            self._directory.mkdir(parents=True, exist_ok=True)
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sock = sock
            sock.bind(("127.0.0.1", 0))
            sock.setblocking(False)
            self.receive_buffer_bytes = self._grow_receive_buffer(sock)
            self._port = sock.getsockname()[1]
            self._address = ("127.0.0.1", self._port)
            self._register()
        except OSError as exc:
            self._close_socket()
            raise can.CanInitializationError(
                f"cannot join exo-loopback channel {channel!r} in {self._directory}: {exc}"
            ) from exc
        super().__init__(channel=channel, **kwargs)
        self._control(_HELLO)

    # ------------------------------------------------------------------ set-up
    @staticmethod
    def _grow_receive_buffer(sock: socket.socket) -> int:
        force = getattr(socket, "SO_RCVBUFFORCE", None)
        try:
            if force is None:
                raise PermissionError
            sock.setsockopt(socket.SOL_SOCKET, force, RECEIVE_BUFFER_BYTES)
        except OSError:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)

    def _register(self) -> None:
        final = self._directory / str(self._port)
        tmp = self._directory / f".{self._port}.tmp"
        tmp.write_text(str(os.getpid()))
        tmp.replace(final)
        self._registration = final

    def _rescan(self) -> None:
        peers = []
        try:
            entries = os.listdir(self._directory)
        except OSError:
            entries = []
        for name in entries:
            if not name.isdigit():
                continue
            port = int(name)
            if port == self._port:
                continue
            if not self._alive(self._directory / name):
                continue
            peers.append(("127.0.0.1", port))
        self._peers = tuple(peers)
        self._peer_ports = frozenset(port for _, port in peers)
        self._dirty = False

    @staticmethod
    def _alive(path: Path) -> bool:
        if _live_pid(path) is not None:
            return True
        with contextlib.suppress(OSError):
            path.unlink()  # a client that died without saying BYE
        return False

    def _refresh_peers(self) -> None:
        # A client that only sends never reads a newcomer's HELLO, but sees the
        # directory change: a stat at most every DIRECTORY_CHECK_PERIOD_S. File systems
        # stamp with a coarse clock, so a second change within one tick keeps the same
        # mtime: while the last change is that recent, every send checks and rescans.
        now = time.monotonic()
        if now >= self._next_dir_check:
            try:
                mtime = os.stat(self._directory_str).st_mtime_ns
            except OSError:
                mtime = -2
            recent = time.time_ns() - mtime < RECENT_CHANGE_NS
            if mtime != self._dir_mtime or recent:
                self._dir_mtime = mtime
                self._dirty = True
            reading = now - self._last_read_s < READING_WINDOW_S
            self._next_dir_check = (
                now
                if recent
                else now + (READING_CHECK_PERIOD_S if reading else DIRECTORY_CHECK_PERIOD_S)
            )
        if now >= self._next_rescan:
            self._next_rescan = now + RESCAN_PERIOD_S
            self._dirty = True
        if self._dirty:
            self._rescan()

    # ------------------------------------------------------------------ I/O
    def _control(self, code: int) -> None:
        self._refresh_peers()
        datagram = HEADER.pack(MAGIC, 0, time.time(), 0, CONTROL, code)
        for peer in self._peers:
            with contextlib.suppress(OSError):
                self._sock.sendto(datagram, peer)  # type: ignore[union-attr]

    def send(self, msg: Message, timeout: float | None = None) -> None:
        self.send_frames((msg,))

    def send_frames(self, messages: Sequence[Message]) -> None:
        """Send frames that leave together (in order) as one datagram."""
        stamp = self._begin_send("send_frames", len(messages))
        parts = []
        seq = self._seq
        for msg in messages:
            seq += 1
            data = msg.data
            if (
                len(data) == 8
                and not msg.is_extended_id
                and not msg.is_fd
                and not msg.is_remote_frame
                and not msg.is_error_frame
                and 0 <= msg.arbitration_id <= 0x7FF
            ):
                # The stack's own traffic: classic 8-byte frames, packed in one call.
                parts.append(
                    _CLASSIC8.pack(
                        MAGIC, seq & 0xFFFFFFFF, stamp, msg.arbitration_id, 0, 8, bytes(data)
                    )
                )
            else:
                try:
                    parts.append(encode_frame(msg, seq, stamp))
                except ValueError as exc:
                    raise can.CanOperationError(str(exc)) from exc
        self._seq = seq
        self._send_datagram(parts[0] if len(parts) == 1 else b"".join(parts), len(messages))

    def send_raw(self, frames: Sequence[tuple[int, bytes]]) -> None:
        """``send_frames`` for classic data frames with standard ids, given as (id, data)."""
        stamp = self._begin_send("send_raw", len(frames))
        parts = []
        seq = self._seq
        for arbitration_id, data in frames:
            seq += 1
            if not 0 <= arbitration_id <= 0x7FF or len(data) > 8:
                raise can.CanOperationError(
                    f"send_raw: frame {arbitration_id:#x} of {len(data)} bytes is not a classic "
                    "frame with a standard id"
                )
            if len(data) == 8:
                parts.append(
                    _CLASSIC8.pack(MAGIC, seq & 0xFFFFFFFF, stamp, arbitration_id, 0, 8, data)
                )
            else:
                parts.append(
                    HEADER.pack(MAGIC, seq & 0xFFFFFFFF, stamp, arbitration_id, 0, len(data))
                    + bytes(data)
                )
        self._seq = seq
        self._send_datagram(parts[0] if len(parts) == 1 else b"".join(parts), len(frames))

    def _begin_send(self, what: str, count: int) -> float:
        """Checks before a send of ``count`` frames; the bus time stamp they carry."""
        if self._sock is None:
            raise can.CanOperationError("exo-loopback bus is shut down")
        if not 0 < count <= MAX_FRAMES_PER_DATAGRAM:
            raise can.CanOperationError(
                f"{what} takes 1-{MAX_FRAMES_PER_DATAGRAM} frames, got {count}"
            )
        self._refresh_peers()
        return time.time()

    def _send_datagram(self, datagram: bytes, count: int) -> None:
        sock = self._sock
        for peer in self._peers:
            try:
                sock.sendto(datagram, peer)  # type: ignore[union-attr]
            except BlockingIOError:
                self.send_drops += count
            except ConnectionRefusedError:
                self._dirty = True
            except OSError as exc:
                if exc.errno in (errno.ENOBUFS, errno.EAGAIN):
                    self.send_drops += count
                else:
                    raise can.CanOperationError(f"exo-loopback send failed: {exc}") from exc
        if self._receive_own:
            with contextlib.suppress(BlockingIOError):
                sock.sendto(datagram, self._address)  # type: ignore[union-attr]

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        self._last_read_s = time.monotonic()
        if self._pending:
            return self._pending.popleft(), False
        if self._pending_raw:
            return message_of(self._pending_raw.popleft(), self._channel), False
        sock = self._sock
        if sock is None:
            raise can.CanOperationError("exo-loopback bus is shut down")
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                datagram, sender = sock.recvfrom(_MAX_DATAGRAM + 1)
            except BlockingIOError:
                if deadline is None:
                    select.select((sock,), (), ())
                    continue
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None, False
                if not select.select((sock,), (), (), remaining)[0]:
                    return None, False
                continue
            except OSError as exc:
                raise can.CanOperationError(f"exo-loopback receive failed: {exc}") from exc
            self._accept(datagram, sender)
            if self._pending:
                return self._pending.popleft(), False
            if deadline is not None and time.monotonic() >= deadline:
                return None, False

    def recv_pending(self, limit: int) -> list[Message]:
        """Every frame already received, up to ``limit``, without waiting.

        What a loop that reads its bus once per tick wants: one call instead of one
        ``recv(timeout=0)`` per frame and a last one to find the queue empty.
        """
        sock = self._sock
        if sock is None:
            raise can.CanOperationError("exo-loopback bus is shut down")
        self._last_read_s = time.monotonic()
        pending = self._pending
        while self._pending_raw:
            pending.append(message_of(self._pending_raw.popleft(), self._channel))
        while len(pending) < limit:
            try:
                datagram, sender = sock.recvfrom(_MAX_DATAGRAM + 1)
            except BlockingIOError:
                break
            except OSError as exc:
                raise can.CanOperationError(f"exo-loopback receive failed: {exc}") from exc
            self._accept(datagram, sender)
        count = min(limit, len(pending))
        frames = [pending.popleft() for _ in range(count)]
        if self._filters is None:
            return frames
        return [frame for frame in frames if self._matches_filters(frame)]

    def recv_raw(self, limit: int, timeout: float = 0.0) -> list[RawFrame]:
        """``recv_pending`` as RawFrame tuples, waiting up to ``timeout`` for the first.

        The same frames, checks and loss counts as ``recv``, without a Message per frame.
        """
        sock = self._sock
        if sock is None:
            raise can.CanOperationError("exo-loopback bus is shut down")
        if self._filters is not None:
            return recv_raw_via_messages(self, limit, timeout, self.recv_pending)
        self._last_read_s = time.monotonic()
        frames: list[RawFrame] = []
        while self._pending and len(frames) < limit:
            frames.append(raw_of(self._pending.popleft()))
        pending_raw = self._pending_raw
        while pending_raw and len(frames) < limit:
            frames.append(pending_raw.popleft())
        deadline = None
        while len(frames) < limit:
            try:
                datagram, sender = sock.recvfrom(_MAX_DATAGRAM + 1)
            except BlockingIOError:
                if frames or timeout <= 0:
                    break
                if deadline is None:
                    deadline = time.monotonic() + timeout
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not select.select((sock,), (), (), remaining)[0]:
                    break
                continue
            except OSError as exc:
                raise can.CanOperationError(f"exo-loopback receive failed: {exc}") from exc
            records = self._accept_records(datagram, sender, raw=True)
            room = limit - len(frames)
            frames.extend(records[:room])  # type: ignore[arg-type]
            pending_raw.extend(records[room:])  # type: ignore[arg-type]
        return frames

    def _accept(self, datagram: bytes, sender: tuple[str, int]) -> None:
        self._pending.extend(self._accept_records(datagram, sender, raw=False))  # type: ignore[arg-type]

    def _accept_records(
        self, datagram: bytes, sender: tuple[str, int], raw: bool
    ) -> list[Message] | list[RawFrame]:
        """The frames of one datagram (Messages, or RawFrames if ``raw``), after its
        checks and the loss count; none for a control, foreign or malformed datagram."""
        host, port = sender[0], sender[1]
        if host != "127.0.0.1":
            self.foreign += 1
            return []
        records: list[tuple[int, Any, int]] | list[tuple[int, RawFrame]] | None = (
            _decode_classic8_raw(datagram) if raw else None
        )
        if records is None:
            try:
                records = decode_datagram(datagram, self._channel)
            except MalformedDatagram as exc:
                self.malformed += 1
                if self.malformed <= 5 or self.malformed % 1000 == 0:
                    log.warning(
                        "exo-loopback %s: dropped malformed datagram from port %d: %s (%d so far)",
                        self._channel,
                        port,
                        exc,
                        self.malformed,
                    )
                return []
            if records[0][1] is None:
                self._dirty = True  # HELLO or BYE: the set of clients changed
                if records[0][2] == _BYE:  # type: ignore[misc]
                    self._last_seq.pop(port, None)
                return []
            if raw:
                records = [(r[0], raw_of(r[1])) for r in records]
        if port != self._port and port not in self._peer_ports:
            # Only registered clients are on the bus; a HELLO has marked a newcomer.
            self._refresh_peers()
            if port not in self._peer_ports:
                self.foreign += 1
                return []
        last = self._last_seq.get(port)
        frames = []
        for record in records:
            seq = record[0]
            if last is not None:
                missing = (seq - last - 1) & 0xFFFFFFFF
                # A restarted sender starts again from 1; that is not loss.
                if 0 < missing < 0x7FFFFFFF and seq != 1:
                    self.frames_lost += missing
            last = seq
            frames.append(record[1])
        self._last_seq[port] = last  # type: ignore[assignment]
        return frames

    def fileno(self) -> int:
        if self._sock is None:
            return -1
        return self._sock.fileno()

    def _kernel_drops(self) -> int:
        """Datagrams the kernel dropped because this socket's queue was full."""
        try:
            lines = Path("/proc/net/udp").read_text().splitlines()[1:]
        except OSError:
            return self.rx_queue_drops
        local = f"0100007F:{self._port:04X}"
        for line in lines:
            fields = line.split()
            if len(fields) > 12 and fields[1] == local:
                return int(fields[-1])
        return self.rx_queue_drops

    def stats(self) -> dict[str, int]:
        """What this client lost or dropped, for reports."""
        if self._sock is not None:
            self.rx_queue_drops = self._kernel_drops()
        return {
            "peers": len(self._peers),
            "frames_lost": self.frames_lost,
            "rx_queue_drops": self.rx_queue_drops,
            "send_drops": self.send_drops,
            "malformed": self.malformed,
            "foreign": self.foreign,
            "receive_buffer_bytes": self.receive_buffer_bytes,
        }

    # ------------------------------------------------------------------ lifecycle
    def _close_socket(self) -> None:
        if self._registration is not None:
            with contextlib.suppress(OSError):
                self._registration.unlink()
            self._registration = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def shutdown(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._control(_BYE)
        self._close_socket()
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list[dict[str, Any]]:
        try:
            root = channel_directory("exo").parent
            names = sorted(p.name for p in root.iterdir() if p.is_dir())
        except (OSError, ValueError):
            return []
        return [{"interface": INTERFACE_NAME, "channel": name} for name in names]
