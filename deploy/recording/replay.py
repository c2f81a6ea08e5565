"""``exo replay``: republish a recording onto Zenoh and its CAN frames onto a bus.

Payloads go out unchanged on their original keys (the recording stores them
bit-exactly, see :mod:`exolink.recording.schemas`), at 1x (or ``speed``x) the
recorded receive timing, or as fast as the subscribers take them. Its publishers
BLOCK rather than drop (unlike the services', which must never wait on a reader),
so a fast replay is lossless.

Status topics (``exo/{device}/status/*``) are not replayed unless asked for with
``--topic``: they describe services that are not running now.

``--device`` picks one exoskeleton of a recording that holds several, and
``--to-device`` sends its topics to a stack running as another device. A recording
made before devices (``exo/left/phase``) goes out under the replay's own device
(``run.device``): its old keys would reach no stack.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import zenoh

from exolink import keys
from exolink.can_bus import BUS_IO_ERRORS, CanBusError, open_bus
from exolink.config import ExoConfig
from exolink.errors import ExoError
from exolink.node import NodeRuntime
from exolink.recording.reading import RecordedMessage, iter_messages

log = logging.getLogger("exo.replay")


class ReplayError(ExoError):
    """A replay could not run (peers missing, bad recording)."""


@dataclass
class ReplayOptions:
    path: Path
    speed: float = 1.0
    as_fast_as_possible: bool = False
    key_exprs: list[str] = field(default_factory=list)
    replay_can: bool = True
    wait_for: list[str] = field(default_factory=list)
    wait_timeout_s: float = 30.0
    # Replay only this device's topics (None: every device in the recording) ...
    device: str | None = None
    # ... and send them as this device's (None: as recorded).
    to_device: str | None = None

    def __post_init__(self) -> None:
        if not 0 < self.speed <= 1000:
            raise ValueError(f"speed must be in (0, 1000], got {self.speed}")


class TopicFilter:
    """Which recorded topics to replay (cached per topic: a recording has few)."""

    def __init__(self, key_exprs: list[str], replay_can: bool, device: str | None = None) -> None:
        self._include = [zenoh.KeyExpr(k) for k in key_exprs]
        self._skip_status = not key_exprs
        self._device = device
        self._replay_can = replay_can
        self._cache: dict[str, bool] = {}

    def __call__(self, msg: RecordedMessage) -> bool:
        if msg.is_can:
            return self._replay_can
        wanted = self._cache.get(msg.topic)
        if wanted is None:
            expr = zenoh.KeyExpr(msg.topic)
            wanted = (
                (not self._include or any(k.intersects(expr) for k in self._include))
                and not (self._skip_status and keys.is_status(msg.topic))
                and keys.on_device(msg.topic, self._device)
            )
            self._cache[msg.topic] = wanted
        return wanted


def schedule(
    messages: Iterator[RecordedMessage], speed: float | None
) -> Iterator[tuple[float, RecordedMessage]]:
    """(seconds after the start at which to send, message); pure. None: no pacing."""
    t0: int | None = None
    for msg in messages:
        if speed is None:
            yield 0.0, msg
            continue
        if t0 is None:
            t0 = msg.log_time_ns
        yield (msg.log_time_ns - t0) / 1e9 / speed, msg


def can_message(msg: RecordedMessage) -> can.Message | None:
    frame = msg.json()
    if frame.get("is_error_frame"):
        return None  # an error frame is the bus's report, not something to send
    return can.Message(
        arbitration_id=int(frame["arbitration_id"]),
        data=bytes.fromhex(frame["data_hex"]),
        is_extended_id=bool(frame["is_extended_id"]),
        is_remote_frame=bool(frame.get("is_remote_frame", False)),
    )


def replay(config: ExoConfig, options: ReplayOptions) -> dict[str, Any]:
    wanted = TopicFilter(options.key_exprs, options.replay_can, options.device)
    if options.to_device is not None:
        # The replay joins that device's stack: --wait-for asks for its services.
        config = config.model_copy(deep=True)
        config.run.device = options.to_device
    own_device = config.run.device

    def destination(topic: str) -> str:
        if options.to_device is not None:
            return keys.move_to_device(topic, options.to_device)
        if keys.split_device(topic)[0] is None:
            return keys.move_to_device(topic, own_device)
        return topic

    with NodeRuntime("replay", config) as rt:
        publishers: dict[str, Any] = {}
        bus: can.BusABC | None = None
        try:
            rt.ready()
            missing = rt.wait_for_peers(options.wait_for, options.wait_timeout_s)
            if missing:
                raise ReplayError(f"services never came up: {missing}")
            counts: dict[str, int] = {}
            started = time.monotonic()
            speed = None if options.as_fast_as_possible else options.speed
            for due_s, msg in schedule(filter(wanted, iter_messages(options.path)), speed):
                if rt.stop_event.is_set():
                    break
                wait = started + due_s - time.monotonic()
                if wait > 0:
                    rt.stop_event.wait(wait)
                if msg.is_can:
                    frame = can_message(msg)
                    if frame is None:
                        continue
                    if bus is None:
                        bus = open_bus(config.can)  # only when the recording has CAN
                    try:
                        bus.send(frame)
                    except BUS_IO_ERRORS as exc:
                        raise CanBusError(f"replay: CAN send failed: {exc!r}") from exc
                else:
                    publisher = publishers.get(msg.topic)
                    if publisher is None:
                        publisher = publishers[msg.topic] = rt.declare(
                            rt.session.declare_publisher(
                                destination(msg.topic),
                                congestion_control=zenoh.CongestionControl.BLOCK,
                                express=False,
                            )
                        )
                    publisher.put(msg.payload())
                counts[msg.topic] = counts.get(msg.topic, 0) + 1
            elapsed = time.monotonic() - started
        finally:
            if bus is not None:
                bus.shutdown()
    log.info("replayed %d messages in %.2f s", sum(counts.values()), elapsed)
    return {
        "path": str(options.path),
        "messages": sum(counts.values()),
        "wall_s": elapsed,
        "per_topic": counts,
    }
