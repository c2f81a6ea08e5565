"""The columnar decoder gives, row for row, the scalar decoder's verdict and values."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exolink.errors import DecodeError
from exolink.message_columns import COLUMN_TYPES, batch_items, column_dtype, decode_columns
from exolink.messages import (
    AssistState,
    GaitState,
    GaitTruth,
    PhaseEstimate,
    TorqueState,
    encode_batch,
)
from exolink.zenoh_session import TopicCounters

EXAMPLES = {
    PhaseEstimate: PhaseEstimate(
        side="left",
        state=GaitState.STANDING,
        phase_pct=42.5,
        confidence=0.75,
        sim_time_s=3.25,
        imu_seq=17,
        seq=9,
        stamp_ns=123,
        origin_ns=100,
    ),
    GaitTruth: GaitTruth(
        side="right",
        walking=True,
        phase_pct=12.0,
        knee_angle_rad=0.3,
        knee_velocity_rad_s=-1.5,
        thigh_angle_rad=0.1,
        sim_time_s=2.0,
        stride_index=4,
        heel_strike=True,
        seq=3,
        stamp_ns=5,
        origin_ns=5,
    ),
    TorqueState: TorqueState(
        side="left",
        motor_id=2,
        assist_state=AssistState.ASSIST,
        error_code=0,
        inputs=3,
        sim_time_s=1.5,
        ref_nm=4.0,
        assist_scale=0.5,
        phase_pct=20.0,
        command_nm=3.5,
        measured_nm=3.4,
        motor_position_rad=0.2,
        motor_velocity_rad_s=0.1,
        motor_torque_nm=3.3,
        temperature_c=30.0,
        seq=7,
        stamp_ns=8,
        origin_ns=6,
    ),
}


def scalar_verdict(cls, payload: bytes) -> bool:
    try:
        cls.decode(payload)
    except DecodeError:
        return False
    return True


@pytest.mark.parametrize("cls", COLUMN_TYPES)
def test_a_valid_message_decodes_to_its_fields(cls) -> None:
    message = EXAMPLES[cls]
    rows, valid = decode_columns(cls, message.encode())
    assert valid.tolist() == [True]
    row = rows[0]
    assert row["seq"] == message.seq and row["stamp_ns"] == message.stamp_ns
    for name in column_dtype(cls).names[6:]:
        value = getattr(message, name)
        if isinstance(value, str):
            continue
        assert row[name] == pytest.approx(float(value), rel=1e-6), name


@settings(max_examples=300, deadline=None)
@given(cls=st.sampled_from(COLUMN_TYPES), data=st.data())
def test_corrupted_rows_are_judged_as_decode_judges_them(cls, data) -> None:
    base = bytearray(EXAMPLES[cls].encode())
    payloads = []
    for _ in range(data.draw(st.integers(1, 6))):
        payload = bytearray(base)
        for _ in range(data.draw(st.integers(0, 3))):
            at = data.draw(st.integers(0, len(payload) - 1))
            payload[at] = data.draw(st.integers(0, 255))
        if data.draw(st.booleans()):
            # A float field set to a special value, where the byte flips rarely land.
            dtype = column_dtype(cls)
            name = data.draw(
                st.sampled_from([n for n in dtype.names if dtype.fields[n][0].kind == "f"])
            )
            kind, at = dtype.fields[name][:2]
            value = data.draw(st.sampled_from([math.nan, math.inf, -1.0, 100.0, 1.5, 0.0]))
            struct.pack_into("<f" if kind.itemsize == 4 else "<d", payload, at, value)
        payloads.append(bytes(payload))
    _, valid = decode_columns(cls, b"".join(payloads))
    assert valid.tolist() == [scalar_verdict(cls, p) for p in payloads]


def test_a_partial_row_is_an_error() -> None:
    with pytest.raises(DecodeError):
        decode_columns(PhaseEstimate, EXAMPLES[PhaseEstimate].encode()[:-1])


def test_batch_items_takes_a_batch_or_a_single_payload() -> None:
    items = [EXAMPLES[GaitTruth].with_header(seq=k, stamp_ns=k).encode() for k in range(1, 4)]
    assert batch_items(encode_batch(items, 0), GaitTruth) == b"".join(items)
    assert batch_items(items[0], GaitTruth) == items[0]
    with pytest.raises(DecodeError):
        batch_items(encode_batch(items, 0), PhaseEstimate)
    with pytest.raises(DecodeError):
        batch_items(encode_batch(items, 0)[:-3], GaitTruth)
    with pytest.raises(DecodeError):
        batch_items(items[0][:-1], GaitTruth)


@settings(max_examples=200, deadline=None)
@given(
    first=st.lists(st.integers(0, 2**32 - 1), max_size=20),
    second=st.lists(st.integers(0, 2**32 - 1), max_size=20),
)
def test_counting_many_equals_counting_one_by_one(first, second) -> None:
    one, many = TopicCounters(), TopicCounters()
    for seq in first + second:
        one.count_received("k", seq)
    many.count_received_many("k", np.array(first, dtype=np.int64))
    many.count_received_many("k", second)
    assert many.snapshot() == one.snapshot()
