"""The reader's own validation of a recording (``exo check``).

Checks what a consumer relies on: magic, every record and chunk CRC, a summary with
statistics and a chunk index that agree with the data, non-decreasing log times,
and per-topic sequence numbers without gaps. It also reads back what the recording
says about the wearer: the true standing intervals on ``exo/{device}/sim/truth/*``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from deploy.recording.core import SequenceBook
from exolink import keys
from exolink.errors import DecodeError
from exolink.messages import GaitTruth
from exolink.metrics import StandingTracker, json_safe
from exolink.recording.reading import TRUNCATION_ERRORS, ReadState, iter_messages
from exolink.recording.schemas import CAN_FRAME_SCHEMA_NAME, RAW_SCHEMA_NAME, classify_payload

TRUTH_PREFIX = "sim/truth/"  # below the device (exolink/keys)


def validate(path: Path, device: str | None = None) -> dict[str, Any]:
    """Check ``path``; with ``device``, that exoskeleton's topics only (its CAN frames
    and the recording's structure are checked either way). Sequence gaps are also
    given per device: a recording of many exoskeletons says whose messages it lost."""
    problems: list[str] = []
    state = ReadState()
    book = SequenceBook()
    per_device: dict[str, SequenceBook] = {}
    standing: dict[str, StandingTracker] = {}
    truth_messages = 0
    messages = can_frames = backwards = 0
    last_log = 0
    try:
        for msg in iter_messages(path, state=state):
            messages += 1
            if msg.log_time_ns < last_log:
                backwards += 1
            last_log = msg.log_time_ns
            if msg.schema == CAN_FRAME_SCHEMA_NAME:
                can_frames += 1
            elif msg.schema != RAW_SCHEMA_NAME:
                if not keys.on_device(msg.topic, device):
                    continue
                owner, below = keys.split_device(msg.topic)
                owner = owner or keys.DEFAULT_DEVICE
                seq = classify_payload(msg.topic, msg.data)[1]
                book.observe(msg.topic, seq)
                per_device.setdefault(owner, SequenceBook()).observe(msg.topic, seq)
                if below.startswith(TRUTH_PREFIX):
                    try:
                        truth = GaitTruth.decode(msg.data)
                    except DecodeError:
                        continue  # a malformed truth sample says nothing of standing
                    truth_messages += 1
                    standing.setdefault(owner, StandingTracker()).update(
                        truth.side, truth.sim_time_s, truth.walking
                    )
    except TRUNCATION_ERRORS as exc:
        problems.append(f"unreadable after {messages} messages: {type(exc).__name__}: {exc}")
    except OSError as exc:
        problems.append(f"cannot read: {exc}")
    if backwards:
        problems.append(f"{backwards} messages with a log time earlier than the previous one")
    if not state.complete and not problems:
        problems.append("no footer: the recording was not finished (try exo recover)")
    summary = None
    if not problems:
        with path.open("rb") as stream:
            try:
                summary = make_reader(stream).get_summary()
            except (*TRUNCATION_ERRORS, OSError) as exc:
                # OSError too: a corrupt footer can point the reader's seek before the
                # start of the file (exo fuzz found it).
                problems.append(f"summary unreadable: {type(exc).__name__}: {exc}")
        if summary is None or summary.statistics is None:
            problems.append("no summary statistics")
        elif summary.statistics.message_count != messages:
            problems.append(
                f"summary counts {summary.statistics.message_count} messages, "
                f"the data section {messages}"
            )
        elif not summary.chunk_indexes:
            problems.append("no chunk index")
    gaps = book.total_gaps
    if gaps:
        losers = ", ".join(
            f"{name} {entry.total_gaps}" for name, entry in per_device.items() if entry.total_gaps
        )
        problems.append(f"{gaps} messages missing (sequence gaps; by device: {losers})")
    if device is not None and not per_device:
        problems.append(f"no message of device {device!r} in the recording")
    return {
        "path": str(path),
        "ok": not problems,
        "problems": problems,
        "messages": messages,
        "can_frames": can_frames,
        "sequence_gaps": gaps,
        "chunks": len(summary.chunk_indexes) if summary is not None else None,
        "topics": book.as_dict(),
        "devices": {
            name: {
                "messages": sum(t["messages"] for t in entry.as_dict().values()),
                "sequence_gaps": entry.total_gaps,
            }
            for name, entry in sorted(per_device.items())
        },
        "truth": {
            "messages": truth_messages,
            "standing_intervals_s": _standing_intervals(standing),
        }
        if truth_messages
        else None,
    }


def _standing_intervals(standing: dict[str, StandingTracker]) -> dict[str, Any]:
    """Per leg for one device (``left``), per device and leg for several (``exo2 left``)."""
    if len(standing) == 1:
        return json_safe(next(iter(standing.values())).intervals)
    return {
        f"{name} {side}": intervals
        for name, tracker in sorted(standing.items())
        for side, intervals in json_safe(tracker.intervals).items()
    }
