import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from exolink.errors import DecodeError
from exolink.messages import (
    HEADER_SIZE,
    IMU_SENSORS,
    GaitState,
    GaitTruth,
    ImuFrame,
    ImuSample,
    PhaseEstimate,
    StatusReport,
    TorqueInputs,
    TorqueMeasured,
    TorqueRef,
    TorqueState,
    decode_any,
)

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
triples = st.tuples(f32, f32, f32)


@given(
    st.sampled_from(["left", "right", "center"]),
    st.sampled_from(["thigh", "shank", "pelvis"]),
    st.floats(0, 1e6),
    triples,
    triples,
    st.integers(0, 2**32 - 1),
    st.integers(0, 2**62),
)
def test_imu_round_trip(side, segment, t, gyro, accel, seq, stamp):
    msg = ImuSample(
        side=side,
        segment=segment,
        sim_time_s=t,
        gyro=gyro,
        accel=accel,
        seq=seq,
        stamp_ns=stamp,
        origin_ns=stamp,
    )
    assert ImuSample.decode(msg.encode()) == msg
    assert decode_any(msg.encode()) == msg


@given(
    st.floats(0, 1e6),
    st.dictionaries(st.sampled_from(IMU_SENSORS), st.tuples(triples, triples)),
    st.integers(0, 2**32 - 1),
)
def test_imu_frame_round_trip_keeps_every_reading_and_every_absence(t, sensors, seq):
    frame = ImuFrame.from_sensors(t, sensors).with_header(seq=seq, stamp_ns=5)
    back = decode_any(frame.encode())
    assert isinstance(back, ImuFrame) and back.seq == seq and back.sim_time_s == t
    for channel in IMU_SENSORS:
        if channel in sensors:
            assert back.reading(*channel) == sensors[channel]
        else:
            assert back.reading(*channel) is None


@given(
    st.sampled_from(["left", "right"]),
    st.integers(1, 127),
    f32,
    f32,
    st.integers(0, 3),
    st.sampled_from(list(GaitState)),
)
def test_torque_state_round_trip_and_its_ref_and_measured_views(
    side, motor_id, ref, measured, inputs, _state
):
    state = TorqueState(
        side=side,
        motor_id=motor_id,
        ref_nm=ref,
        measured_nm=measured,
        command_nm=ref,
        inputs=inputs,
        sim_time_s=2.5,
        seq=9,
        stamp_ns=20,
        origin_ns=10,
    )
    assert TorqueState.decode(state.encode()) == state
    assert state.as_ref().ref_nm == ref and state.as_ref().origin_ns == 10
    assert state.as_measured().measured_nm == measured and state.as_measured().seq == 9


def test_torque_state_decoder_rejects_nan_command_unknown_inputs_and_the_center():
    with pytest.raises(DecodeError, match="command_nm"):
        TorqueState.decode(TorqueState(command_nm=math.nan).encode())
    with pytest.raises(DecodeError, match="inputs"):
        TorqueState.decode(TorqueState(inputs=TorqueInputs.SENSOR * 2).encode())
    with pytest.raises(DecodeError, match="per leg"):
        TorqueState.decode(TorqueState(side="center").encode())


def test_imu_frame_decoder_rejects_unknown_sensors_and_bad_time():
    payload = bytearray(ImuFrame.from_sensors(1.0, {}).encode())
    payload[HEADER_SIZE + 8] = 0x20  # a sixth sensor that does not exist
    with pytest.raises(DecodeError, match="unknown sensors"):
        ImuFrame.decode(bytes(payload))
    with pytest.raises(DecodeError, match="sim_time_s"):
        ImuFrame.decode(ImuFrame.from_sensors(math.nan, {}).encode())
    with pytest.raises(DecodeError, match="153"):
        ImuFrame.decode(ImuFrame().encode()[:-1])


@given(
    st.floats(0, 99.98999786376953, width=32),
    st.floats(0, 1, width=32),
    st.sampled_from(list(GaitState)),
)
def test_phase_round_trip(phase, confidence, state):
    msg = PhaseEstimate(
        side="left",
        state=state,
        phase_pct=phase,
        confidence=confidence,
        sim_time_s=1.5,
        imu_seq=7,
        seq=3,
        stamp_ns=11,
        origin_ns=10,
    )
    assert PhaseEstimate.decode(msg.encode()) == msg


@pytest.mark.parametrize("phase", [math.nan, math.inf, -0.5, 100.0, 250.0])
def test_phase_decoder_rejects_out_of_range(phase):
    payload = PhaseEstimate(phase_pct=phase).encode()
    with pytest.raises(DecodeError):
        PhaseEstimate.decode(payload)


def test_decoder_rejects_wrong_length_schema_and_version():
    good = TorqueRef(ref_nm=1.0).encode()
    with pytest.raises(DecodeError):
        TorqueRef.decode(good[:-1])
    with pytest.raises(DecodeError):
        PhaseEstimate.decode(good)
    bumped = struct.pack("<H", TorqueRef.SCHEMA_ID) + bytes([99]) + good[3:]
    with pytest.raises(DecodeError):
        TorqueRef.decode(bumped)
    with pytest.raises(DecodeError):
        decode_any(b"\x01")
    with pytest.raises(DecodeError):
        decode_any(struct.pack("<H", 999) + bytes(HEADER_SIZE))


def test_truth_nan_phase_allowed_only_when_standing():
    standing = GaitTruth(walking=False, phase_pct=math.nan)
    assert math.isnan(GaitTruth.decode(standing.encode()).phase_pct)
    with pytest.raises(DecodeError):
        GaitTruth.decode(GaitTruth(walking=True, phase_pct=math.nan).encode())


def test_torque_measured_rejects_nan_command():
    with pytest.raises(DecodeError):
        TorqueMeasured.decode(TorqueMeasured(command_nm=math.nan).encode())


def test_bad_enum_codes_are_decode_errors():
    payload = bytearray(PhaseEstimate(phase_pct=10).encode())
    payload[HEADER_SIZE + 1] = 77  # state byte
    with pytest.raises(DecodeError):
        PhaseEstimate.decode(bytes(payload))
    payload = bytearray(ImuSample().encode())
    payload[HEADER_SIZE] = 9  # side byte
    with pytest.raises(DecodeError):
        ImuSample.decode(bytes(payload))


def test_status_round_trip_and_rejection():
    report = StatusReport(
        service="phase", state="running", seq=2, stamp_ns=5, counters={"published": 3}
    )
    assert StatusReport.decode(report.encode()) == report
    event = {
        "kind": "safety",
        "side": "right",
        "from_state": "ASSIST",
        "to_state": "FAULT",
        "reason": "CAN replies stale",
        "t_s": 12.5,
    }
    with_event = StatusReport(service="torque", state="FAULT", seq=3, stamp_ns=6, events=[event])
    assert StatusReport.decode(with_event.encode()).events == [event]
    for bad in (b"not json", b"{}", b'{"schema": "exo.status", "version": 9}'):
        with pytest.raises(DecodeError):
            StatusReport.decode(bad)


def test_header_carries_origin_for_hop_tracing():
    msg = PhaseEstimate(phase_pct=5).with_header(seq=9, stamp_ns=200, origin_ns=100)
    decoded = PhaseEstimate.decode(msg.encode())
    assert (decoded.seq, decoded.stamp_ns, decoded.origin_ns) == (9, 200, 100)


def _phase_v1(message: PhaseEstimate, seq: int = 1) -> bytes:
    """A PhaseEstimate as version 1 wrote it: no source byte."""
    v2 = message.encode_with(seq, 10, 5)
    return v2[:2] + bytes([1]) + v2[3:-1]


def test_phase_estimate_carries_its_source_and_version_1_still_reads():
    from exolink.message_columns import batch_items, decode_columns
    from exolink.messages import PhaseSource

    message = PhaseEstimate(phase_pct=12.5, source=PhaseSource.THIGH)
    assert PhaseEstimate.decode(message.encode()).source is PhaseSource.THIGH
    old = PhaseEstimate.decode(_phase_v1(message))
    assert old.source is PhaseSource.UNKNOWN and old.phase_pct == 12.5
    bad_source = message.encode()[:-1] + bytes([200])
    with pytest.raises(DecodeError):
        PhaseEstimate.decode(bad_source)
    with pytest.raises(DecodeError):  # a version-2 header on a version-1 body
        PhaseEstimate.decode(message.encode()[:-1])
    # A recording of version-1 estimates, read in columns, widens to today's rows.
    items = b"".join(_phase_v1(message, seq) for seq in range(3))
    rows, valid = decode_columns(PhaseEstimate, items)
    assert valid.all() and list(rows["seq"]) == [0, 1, 2]
    assert set(rows["source"]) == {0} and set(rows["phase_pct"]) == {12.5}
    assert batch_items(_phase_v1(message), PhaseEstimate) == _phase_v1(message)
