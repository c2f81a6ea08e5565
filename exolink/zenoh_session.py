"""Zenoh session helpers: loopback-only configs, typed publishers and validating subscribers."""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import numpy as np
import zenoh

from exolink import keys
from exolink.access import OBSERVERS, acl_for, observer_acl
from exolink.config import ZenohConfig
from exolink.errors import DecodeError
from exolink.message_columns import batch_items, decode_columns
from exolink.messages import MAX_BATCH_ITEMS, Message, decode_all, encode_batch

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)

DROP_WAIT_US = 50
DATA_QUEUE_BATCHES = 16


def zenoh_config(
    settings: ZenohConfig, device: str = keys.DEFAULT_DEVICE, *, local_operator: bool = True
) -> zenoh.Config:
    """Translate our config into a zenoh.Config with multicast scouting always off;
    its access rules (if on) are those of ``device``'s stack (``local_operator``:
    ``run.local_operator``)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(settings.listen))
    conf.insert_json5("connect/endpoints", json.dumps(settings.connect))
    # Services start in any order; retry quickly so a late peer is found within ~100 ms.
    conf.insert_json5(
        "connect/retry",
        json.dumps({"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2}),
    )
    # Data is published with CongestionControl.DROP (TypedPublisher): a full link queue
    # drops for that link alone. Zenoh waits this long (µs) for room once before it
    # drops; its default, 1 ms, would hold every put of a publisher to a stalled reader.
    conf.insert_json5(
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop", str(DROP_WAIT_US)
    )
    # Room for a reader's hiccup before anything is dropped: batches of up to 64 KiB,
    # several seconds of the stack's whole data stream.
    conf.insert_json5("transport/link/tx/queue/size/data", str(DATA_QUEUE_BATCHES))
    if settings.identity is not None:
        usrpwd: dict[str, str] = {"user": settings.identity, "password": settings.password or ""}
        if settings.dictionary_file is not None:
            usrpwd["dictionary_file"] = settings.dictionary_file
        conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    if settings.tls_root_ca is not None:
        conf.insert_json5(
            "transport/link/tls/root_ca_certificate", json.dumps(settings.tls_root_ca)
        )
    if settings.access_control:
        assert settings.identity is not None
        rules = (
            observer_acl(device)
            if settings.identity in OBSERVERS
            else acl_for(settings.identity, device, local_operator=local_operator)
        )
        conf.insert_json5("access_control", json.dumps(rules))
        # Links go only where the config says (exolink/access.py: their direction
        # decides who is authenticated); gossip would open others.
        conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


def open_session(
    settings: ZenohConfig, device: str = keys.DEFAULT_DEVICE, *, local_operator: bool = True
) -> zenoh.Session:
    return zenoh.open(zenoh_config(settings, device, local_operator=local_operator))


def answer_flushes(session: zenoh.Session, name: str, device: keys.DeviceKeys) -> Any:
    """Declare ``exo/{device}/flush/{name}``: the reply leaves only after this session's
    receive path has handed on every sample that arrived before the query."""
    key = device.flush(name)
    return session.declare_queryable(key, lambda query: query.reply(key, b""))


@dataclass
class FlushResult:
    answered: list[str]
    waited_s: float


def flush_to_subscribers(
    session: zenoh.Session, timeout_s: float, device: keys.DeviceKeys
) -> FlushResult:
    """Wait until every reachable subscriber has taken in what this session sent.

    Closing a session discards the batches still queued for a reader that is behind
    (a starved observer can be hundreds of milliseconds behind a 500 Hz stream). The
    query travels behind those batches on each link, so each reply proves its peer
    got them. Bounded: a peer that does not answer within ``timeout_s`` is given up.
    """
    started = time.monotonic()
    answered = []
    for reply in session.get(
        device.all_flush,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        congestion_control=zenoh.CongestionControl.BLOCK,
        allowed_destination=zenoh.Locality.REMOTE,
        timeout=timeout_s,
    ):
        if reply.ok is not None:
            answered.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
    return FlushResult(sorted(answered), time.monotonic() - started)


@dataclass
class TopicCounters:
    """Per-key traffic counters kept by every node, reported at exit."""

    published: dict[str, int] = field(default_factory=dict)
    received: dict[str, int] = field(default_factory=dict)
    malformed: dict[str, int] = field(default_factory=dict)
    gaps: dict[str, int] = field(default_factory=dict)
    _last_seq: dict[str, int] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def count_published(self, key: str) -> None:
        self.published[key] = self.published.get(key, 0) + 1

    def count_received(self, key: str, seq: int) -> None:
        with self._lock:
            self.received[key] = self.received.get(key, 0) + 1
            last = self._last_seq.get(key)
            if last is not None:
                missing = (seq - last - 1) & 0xFFFFFFFF
                # A restarted publisher starts again from seq 1; that is not loss.
                if 0 < missing < 0x7FFFFFFF and seq != 1:
                    self.gaps[key] = self.gaps.get(key, 0) + missing
            self._last_seq[key] = seq

    def count_received_many(self, key: str, seqs: Sequence[int] | np.ndarray) -> None:
        """``count_received`` for each of ``seqs`` in order, at once (the same rule)."""
        seq = np.asarray(seqs, dtype=np.int64)
        if not seq.size:
            return
        with self._lock:
            last = self._last_seq.get(key)
            seq_from = seq if last is None else np.concatenate([[last], seq])
            missing = (seq_from[1:] - seq_from[:-1] - 1) & 0xFFFFFFFF
            lost = int(missing[(missing > 0) & (missing < 0x7FFFFFFF) & (seq_from[1:] != 1)].sum())
            self.received[key] = self.received.get(key, 0) + int(seq.size)
            if lost:
                self.gaps[key] = self.gaps.get(key, 0) + lost
            self._last_seq[key] = int(seq[-1])

    def count_malformed(self, key: str, count: int = 1) -> None:
        with self._lock:
            self.malformed[key] = self.malformed.get(key, 0) + count

    def snapshot(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {
                "published": dict(self.published),
                "received": dict(self.received),
                "malformed": dict(self.malformed),
                "gaps": dict(self.gaps),
            }


class TypedPublisher(Generic[M]):
    """Publishes one message type on one key, stamping sequence number and send time."""

    def __init__(
        self, session: zenoh.Session, key: str, msg_type: type[M], counters: TopicCounters
    ) -> None:
        self.key = key
        self.msg_type = msg_type
        self._counters = counters
        self._seq = 0
        # DROP, not BLOCK: a publisher's put waits for every subscriber's link, so with
        # BLOCK one stalled observer (a recorder or dashboard stopped for 5 s) froze the
        # IMU source and the torque loop with it (docs/performance.md). With DROP only
        # the stalled link loses samples, and every loss shows as a sequence gap in
        # that reader's counters, `exo check` and the report. Not express: batching on
        # the link costs far less CPU per sample at 500-1000 Hz than one socket write.
        self._publisher = session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.DROP, express=False
        )

    def put(self, message: M, origin_ns: int | None = None, stamp_ns: int | None = None) -> int:
        """Publish with the next sequence number; return that sequence number.

        ``stamp_ns`` defaults to now; a node may pass the time of the event the message
        reports (the torque service stamps a TorqueRef with its CAN command's send time).
        """
        if type(message) is not self.msg_type:
            raise TypeError(
                f"{self.key} carries {self.msg_type.__name__}, not {type(message).__name__}"
            )
        self._seq += 1
        stamp_ns = time.time_ns() if stamp_ns is None else stamp_ns
        self._publisher.put(
            message.encode_with(self._seq, stamp_ns, stamp_ns if origin_ns is None else origin_ns)
        )
        self._counters.count_published(self.key)
        return self._seq

    def put_many(self, entries: list[tuple[M, int | None, int | None]]) -> None:
        """Publish ``(message, origin_ns, stamp_ns)`` entries as one batch (one put).

        Each message gets its own sequence number and stamps, exactly as if put one by
        one (``exolink.messages.encode_batch``); a single entry goes out as a plain
        message. For observer-only topics: a reader sees the batch's first message only
        when the last is made.
        """
        if not entries:
            return
        encoded = []
        for message, origin_ns, stamp_ns in entries:
            if type(message) is not self.msg_type:
                raise TypeError(
                    f"{self.key} carries {self.msg_type.__name__}, not {type(message).__name__}"
                )
            self._seq += 1
            stamp_ns = time.time_ns() if stamp_ns is None else stamp_ns
            encoded.append(
                message.encode_with(
                    self._seq, stamp_ns, stamp_ns if origin_ns is None else origin_ns
                )
            )
        for start in range(0, len(encoded), MAX_BATCH_ITEMS):
            chunk = encoded[start : start + MAX_BATCH_ITEMS]
            self._publisher.put(
                chunk[0] if len(chunk) == 1 else encode_batch(chunk, time.time_ns())
            )
        published = self._counters.published
        published[self.key] = published.get(self.key, 0) + len(encoded)

    def undeclare(self) -> None:
        self._publisher.undeclare()


class TelemetryBatch:
    """Holds a node's observer-only messages and publishes them every N ticks.

    Each put that leaves alone wakes Zenoh's writer and every subscriber's reader
    threads; that wake-up, not the message, is most of its CPU cost (measured in
    docs/performance.md). A flush sends each publisher's messages as one batch
    (``TypedPublisher.put_many``): one put per key. Every message keeps the stamp of
    the moment it describes, so nothing downstream sees the batching but the delay.
    For topics no control decision waits on; ``ticks=1`` publishes at once.
    """

    def __init__(self, ticks: int) -> None:
        if ticks < 1:
            raise ValueError(f"a telemetry batch spans at least 1 tick, got {ticks}")
        self._ticks = ticks
        self._count = 0
        self._pending: dict[TypedPublisher[Any], list[tuple[Message, int | None, int]]] = {}

    def add(
        self,
        publisher: TypedPublisher[Any],
        message: Message,
        origin_ns: int | None = None,
        stamp_ns: int | None = None,
    ) -> None:
        if stamp_ns is None:
            stamp_ns = time.time_ns()
        entries = self._pending.get(publisher)
        if entries is None:
            entries = self._pending[publisher] = []
        entries.append((message, origin_ns, stamp_ns))

    def tick(self) -> None:
        self._count += 1
        if self._count >= self._ticks:
            self.flush()

    def flush(self) -> None:
        self._count = 0
        pending, self._pending = self._pending, {}
        for publisher, entries in pending.items():
            publisher.put_many(entries)


class LatestValue(Generic[M]):
    """The newest message on a key and when it arrived (a one-slot ring buffer)."""

    def __init__(self) -> None:
        self._value: tuple[M, float] | None = None

    def set(self, message: M) -> None:
        # A single attribute store is atomic under the GIL: no lock on the hot path.
        self._value = (message, time.monotonic())

    def get(self) -> tuple[M, float] | None:
        return self._value


class RateLimitedLog:
    """Logs the first few occurrences of a condition, then one line per interval."""

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0, burst: int = 5) -> None:
        self._logger = logger
        self._interval_s = interval_s
        self._burst = burst
        self._count = 0
        self._next_s = 0.0

    def warning(self, msg: str, *args: object) -> None:
        self._count += 1
        now = time.monotonic()
        if self._count <= self._burst or now >= self._next_s:
            self._logger.warning(msg + " (%d so far)", *args, self._count)
            self._next_s = now + self._interval_s


class PolledSubscription(Generic[M]):
    """A Zenoh subscription read by its owner's loop; see ``NodeRuntime.subscribe_polled``."""

    def __init__(
        self,
        subscriber: Any,
        handler: Callable[..., M | None],
        wake: Callable[[], None] | None = None,
    ) -> None:
        self._subscriber = subscriber
        self._decode = handler
        self._wake = wake

    def receive(self, callback: Callable[[M], None], stop: threading.Event) -> bool:
        """Block until a sample arrives (Zenoh waits without the GIL), then hand on what
        it holds, as ``drain`` does. False, with nothing handed on, once ``stop`` is
        set: a thread that reads this way is stopped by setting ``stop`` and calling
        ``wake`` (a subscription cannot be undeclared while a thread waits on it)."""
        sample = self._subscriber.recv()
        if stop.is_set():
            return False
        for message in self._decode(sample):
            callback(message)
        return True

    def wake(self) -> None:
        """Give a thread blocked in ``receive`` a sample (empty, this session only)."""
        if self._wake is not None:
            self._wake()

    def drain(self, callback: Callable[[M], None], limit: int = 256) -> int:
        """Decode, validate and count what arrived, oldest first; hand each valid
        message (each item of a batch) to ``callback``. At most ``limit`` samples per
        call; returns how many came."""
        taken = 0
        try_recv = self._subscriber.try_recv
        while taken < limit:
            sample = try_recv()
            if sample is None:
                break
            taken += 1
            for message in self._decode(sample):
                callback(message)
        return taken


class PolledColumns:
    """A polled subscription whose messages come out as numpy rows (``message_columns``),
    for a loop that takes a stream in bulk: each payload (one message or a batch) is
    judged as ``make_decoding_handler`` judges it (a batch with a bad item is dropped
    whole, counted once) at a fraction of the cost of a dataclass per message."""

    def __init__(
        self,
        subscriber: Any,
        msg_type: type[Message],
        counters: TopicCounters,
        malformed_log: RateLimitedLog,
        only_keys: frozenset[str] | None,
    ) -> None:
        self._subscriber = subscriber
        self._type = msg_type
        self._counters = counters
        self._malformed_log = malformed_log
        self._only_keys = only_keys

    def drain(self, limit: int = 256) -> list[np.ndarray]:
        """The valid rows of each payload that arrived, oldest first (at most ``limit``
        payloads per call), each counted as received."""
        out = []
        try_recv = self._subscriber.try_recv
        for _ in range(limit):
            sample = try_recv()
            if sample is None:
                break
            key = str(sample.key_expr)
            if self._only_keys is not None and key not in self._only_keys:
                continue
            try:
                rows, valid = decode_columns(
                    self._type, batch_items(sample.payload.to_bytes(), self._type)
                )
                if not valid.all():
                    raise DecodeError(f"{int((~valid).sum())} of {len(valid)} items invalid")
            except DecodeError as exc:
                self._counters.count_malformed(key)
                self._malformed_log.warning(
                    "dropped malformed %s on %s: %s", self._type.__name__, key, exc
                )
                continue
            self._counters.count_received_many(key, rows["seq"])
            out.append(rows)
        return out


def make_decoding_handler(
    msg_type: type[M],
    counters: TopicCounters,
    callback: Callable[[M], None] | None,
    malformed_log: RateLimitedLog,
    only_keys: frozenset[str] | None = None,
) -> Callable[[zenoh.Sample], list[M]]:
    """Wrap a message callback so that only validated messages ever reach it; the
    handler also returns the messages (one, every item of a batch, or none if dropped),
    for a loop that polls.

    ``only_keys``: a wildcard subscription's keys that carry ``msg_type``; samples on
    other keys it matches (``exo/{device}/*/phase`` also matches
    ``exo/{device}/status/phase``) are not this subscription's business and are
    ignored, not counted as malformed. A batch with one bad item is dropped whole,
    counted once.
    """

    def handler(sample: zenoh.Sample) -> list[M]:
        key = str(sample.key_expr)
        if only_keys is not None and key not in only_keys:
            return []
        payload = sample.payload.to_bytes()
        try:
            messages = decode_all(payload, msg_type)
        except DecodeError as exc:
            counters.count_malformed(key)
            malformed_log.warning("dropped malformed %s on %s: %s", msg_type.__name__, key, exc)
            return []
        for message in messages:
            counters.count_received(key, message.seq)
            if callback is not None:
                callback(message)
        return messages

    return handler
