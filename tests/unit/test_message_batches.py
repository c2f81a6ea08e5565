"""Batches: several messages of one publisher in one payload, each item intact."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from deploy.recording.core import RecordingCore
from exolink.errors import DecodeError
from exolink.messages import (
    HEADER,
    GaitTruth,
    PhaseEstimate,
    TorqueState,
    decode_all,
    decode_any,
    encode_batch,
    is_batch,
    split_batch,
)

finite = st.floats(-1e3, 1e3, allow_nan=False, width=32)


@given(st.lists(st.tuples(finite, finite, st.integers(0, 2**31)), min_size=1, max_size=40))
def test_a_batch_decodes_to_exactly_the_messages_put_in(values):
    items = [
        TorqueState(side="left", ref_nm=ref, command_nm=cmd).encode_with(seq + k, 10 * k, 5 * k)
        for k, (ref, cmd, seq) in enumerate(values)
    ]
    payload = encode_batch(items, stamp_ns=99)
    assert is_batch(payload)
    assert split_batch(payload) == items
    decoded = decode_all(payload, TorqueState)
    assert [m.encode_with(m.seq, m.stamp_ns, m.origin_ns) for m in decoded] == items
    assert decode_all(payload) == decoded
    assert HEADER.unpack_from(payload)[3] == values[0][2]  # the first item's seq


def test_a_plain_message_is_a_batch_of_one_for_decode_all():
    payload = PhaseEstimate(phase_pct=12.5).encode_with(3, 4, 5)
    assert not is_batch(payload)
    assert decode_all(payload) == [decode_any(payload)]


def _truths(n: int) -> list[bytes]:
    return [
        GaitTruth(side="right", sim_time_s=k * 0.002).encode_with(k + 1, 10 + k, 10 + k)
        for k in range(n)
    ]


@pytest.mark.parametrize(
    "mangle, reason",
    [
        (lambda p: p[:-1], "expected"),
        (lambda p: p + b"\0", "expected"),
        (lambda p: p[:26], "shorter"),
        (lambda p: p[:24] + (77).to_bytes(2, "little") + p[26:], "unknown schema"),
        (lambda p: p[:26] + (0).to_bytes(2, "little") + p[28:], "count"),
        (lambda p: p[:26] + (5000).to_bytes(2, "little") + p[28:], "count"),
        (lambda p: p[:2] + b"\x09" + p[3:], "version"),
    ],
)
def test_a_broken_batch_is_a_decode_error(mangle, reason):
    with pytest.raises(DecodeError, match=reason):
        decode_all(mangle(encode_batch(_truths(3), 1)))


def test_a_batch_of_mixed_types_or_of_the_wrong_type_is_refused():
    first, second = _truths(2)
    stranger = PhaseEstimate(side="right").encode_with(2, 11, 11).ljust(len(second), b"\0")
    with pytest.raises(DecodeError, match="another schema"):
        split_batch(encode_batch([first, second], 1).replace(second, stranger))
    with pytest.raises(DecodeError):
        decode_all(encode_batch([first, second], 1), PhaseEstimate)
    with pytest.raises(DecodeError, match="decode_all"):
        decode_any(encode_batch([first, second], 1))
    with pytest.raises(ValueError):
        encode_batch([], 1)


class _Sink:
    def __init__(self) -> None:
        self.messages: list[tuple[int, bytes, int]] = []
        self._ids = 0

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        self._ids += 1
        return self._ids

    def register_channel(self, topic, message_encoding, schema_id, metadata=None) -> int:
        self._ids += 1
        return self._ids

    def add_message(self, channel_id, log_time, data, publish_time, sequence=0) -> None:
        self.messages.append((sequence, data, publish_time))


def test_the_recorder_stores_the_items_of_a_batch_not_the_batch():
    sink = _Sink()
    core = RecordingCore(sink)
    items = _truths(5)
    core.on_payload("exo/exo1/sim/truth/right", encode_batch(items, 123), receive_ns=1_000)
    assert [data for _, data, _ in sink.messages] == items
    assert [seq for seq, _, _ in sink.messages] == [1, 2, 3, 4, 5]
    assert [stamp for _, _, stamp in sink.messages] == [10, 11, 12, 13, 14]
    assert core.summary()["sequence_gaps"] == 0
    assert core.summary()["raw_payloads"] == 0


def test_the_recorder_keeps_a_broken_batch_as_raw_bytes():
    sink = _Sink()
    core = RecordingCore(sink)
    core.on_payload("exo/exo1/sim/truth/right", encode_batch(_truths(2), 1)[:-2], receive_ns=1_000)
    assert len(sink.messages) == 1
    assert core.summary()["raw_payloads"] == 1
