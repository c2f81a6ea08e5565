"""The MIT-mode codec against outside vectors, an independent packer, and the DBC via cantools."""

from __future__ import annotations

import json
import math
import os
import socket
import threading
import timeit
from pathlib import Path

import can
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from exolink import can_codec as cc
from exolink.dbc import load_dbc
from exolink.errors import CanProtocolError, ConfigError, DecodeError

SHARED_DIR = Path(
    os.environ.get("EXO_SHARED_DIR", Path(__file__).resolve().parents[2].parent / "shared")
)
VECTORS = SHARED_DIR / "vectors" / "mit-ak80-9-tmotorcancontrol.json"
R = cc.AK80_9_V1
FIELDS = ("p", "v", "kp", "kd", "t")
BITS = {"p": 16, "v": 12, "kp": 12, "kd": 12, "t": 12}


def _vectors() -> dict:
    if not VECTORS.is_file():
        pytest.skip(f"outside CAN vectors not found at {VECTORS} (set EXO_SHARED_DIR)")
    return json.loads(VECTORS.read_text())


def _unpack_command_fields(data: bytes) -> dict[str, int]:
    # Read the fields as one 64-bit big-endian word: an independent view of the layout.
    word = int.from_bytes(data, "big")
    return {
        "p": word >> 48,
        "v": (word >> 36) & 0xFFF,
        "kp": (word >> 24) & 0xFFF,
        "kd": (word >> 12) & 0xFFF,
        "t": word & 0xFFF,
    }


def _reply_fields(data: bytes) -> tuple[int, int, int]:
    word = int.from_bytes(data[1:6], "big")
    return word >> 24, (word >> 12) & 0xFFF, word & 0xFFF


def _reference_uint(x: float, lo: float, hi: float, bits: int) -> int:
    clamped = min(max(x, lo), hi)
    return math.floor((clamped - lo) * (2**bits - 1) / (hi - lo))


def _reference_pack(p: float, v: float, kp: float, kd: float, t: float, r: cc.MitRanges) -> bytes:
    word = (
        _reference_uint(p, r.p_min, r.p_max, 16) << 48
        | _reference_uint(v, r.v_min, r.v_max, 12) << 36
        | _reference_uint(kp, r.kp_min, r.kp_max, 12) << 24
        | _reference_uint(kd, r.kd_min, r.kd_max, 12) << 12
        | _reference_uint(t, r.t_min, r.t_max, 12)
    )
    return word.to_bytes(8, "big")


def _wide(lo: float, hi: float) -> st.SearchStrategy[float]:
    # Include out-of-range values (they clamp) but stay finite.
    margin = 0.2 * (hi - lo)
    return st.floats(lo - margin, hi + margin, allow_nan=False, allow_infinity=False)


commands = st.builds(
    cc.MitCommand,
    p_des=_wide(R.p_min, R.p_max),
    v_des=_wide(R.v_min, R.v_max),
    kp=_wide(R.kp_min, R.kp_max),
    kd=_wide(R.kd_min, R.kd_max),
    t_ff=_wide(R.t_min, R.t_max),
)
replies = st.builds(
    cc.MitReply,
    motor_id=st.integers(1, 0x7F),
    position=_wide(R.p_min, R.p_max),
    velocity=_wide(R.v_min, R.v_max),
    torque=_wide(R.t_min, R.t_max),
    temperature_c=st.floats(0, 255),
    error=st.sampled_from(list(cc.MitError)),
)


# ----------------------------------------------------------------------------- vectors


def test_vectors_ranges_are_our_default_ranges() -> None:
    ranges = _vectors()["ranges"]
    assert (ranges["P_min"], ranges["P_max"]) == (R.p_min, R.p_max)
    assert (ranges["V_min"], ranges["V_max"]) == (R.v_min, R.v_max)
    assert (ranges["Kp_min"], ranges["Kp_max"]) == (R.kp_min, R.kp_max)
    assert (ranges["Kd_min"], ranges["Kd_max"]) == (R.kd_min, R.kd_max)
    assert (ranges["T_min"], ranges["T_max"]) == (R.t_min, R.t_max)


def test_encode_matches_outside_host_within_one_lsb_on_every_field() -> None:
    vectors = _vectors()["commands"]
    assert len(vectors) == 206
    worst = 0
    exact_frames = 0
    for vec in vectors:
        cmd = cc.MitCommand(vec["p_des"], vec["v_des"], vec["kp"], vec["kd"], vec["t_ff"])
        ours = cc.encode_command(cmd, R)
        theirs = bytes(vec["data"])
        exact_frames += ours == theirs
        a, b = _unpack_command_fields(ours), _unpack_command_fields(theirs)
        for name in FIELDS:
            diff = abs(a[name] - b[name])
            worst = max(worst, diff)
            assert diff <= 1, f"{name} differs by {diff} LSB for {vec}"
    assert worst == 1  # their 2^bits/span scale truncates differently from the firmware
    assert exact_frames > 0


def test_decoding_outside_host_frames_reproduces_their_inputs_within_one_lsb() -> None:
    for vec in _vectors()["commands"]:
        decoded = cc.decode_command(bytes(vec["data"]), R)
        for value, lo, hi, name in (
            (vec["p_des"], R.p_min, R.p_max, "p"),
            (vec["v_des"], R.v_min, R.v_max, "v"),
            (vec["kp"], R.kp_min, R.kp_max, "kp"),
            (vec["kd"], R.kd_min, R.kd_max, "kd"),
            (vec["t_ff"], R.t_min, R.t_max, "t"),
        ):
            got = getattr(decoded, {"p": "p_des", "v": "v_des", "t": "t_ff"}.get(name, name))
            # Their packing can sit up to 2 LSB below the clamped input at the top of the range.
            assert abs(got - min(max(value, lo), hi)) <= 2.0 * R.lsb(name) + 1e-12


def test_reply_parse_matches_outside_host_floats() -> None:
    vectors = _vectors()["replies"]
    assert len(vectors) == 104
    short = 0
    for vec in vectors:
        short += len(vec["data"]) == 6
        reply = cc.decode_reply(bytes(vec["data"]), R)
        assert reply.motor_id == vec["motor_id"]
        assert reply.position == pytest.approx(vec["position"], rel=1e-12, abs=1e-12)
        assert reply.velocity == pytest.approx(vec["velocity"], rel=1e-12, abs=1e-12)
        assert reply.torque == pytest.approx(vec["current_or_torque"], rel=1e-12, abs=1e-12)
        assert reply.temperature_c == vec["temperature"]
        assert reply.error == vec["error"]
        # Re-packing the parsed floats lands on the same code or (float truncation) 1 below.
        again = cc.encode_reply(reply, R)
        assert len(again) == len(vec["data"])
        assert again[0] == vec["data"][0] and again[6:] == bytes(vec["data"][6:])
        theirs = _reply_fields(bytes(vec["data"]))
        for mine, their in zip(_reply_fields(again), theirs, strict=True):
            assert 0 <= their - mine <= 1
    assert short == 1  # the original mini-cheetah 6-byte reply: no temperature, no error


def test_short_reply_form() -> None:
    reply = cc.classify_frame(0, bytes([1, 128, 0, 128, 8, 0]), R)
    assert isinstance(reply, cc.MitReply)
    assert reply.temperature_c is None and reply.error is None
    with pytest.raises(CanProtocolError, match="neither"):
        cc.encode_reply(cc.MitReply(1, 0.0, 0.0, 0.0, None, cc.MitError.NONE), R)
    with pytest.raises(CanProtocolError, match="DLC"):
        cc.classify_frame(1, bytes(6), R)


def test_special_frames_match_vectors() -> None:
    special = _vectors()["special_frames"]
    assert bytes(special["enter_motor_mode"]) == cc.ENTER_MOTOR_MODE
    assert bytes(special["exit_motor_mode"]) == cc.EXIT_MOTOR_MODE
    assert bytes(special["set_zero"]) == cc.SET_ZERO


# ----------------------------------------------------------------------------- packing


def test_float_packing_rules() -> None:
    assert cc.float_to_uint(-12.5, -12.5, 12.5, 16) == 0
    assert cc.float_to_uint(12.5, -12.5, 12.5, 16) == 65535
    assert cc.float_to_uint(99.0, -12.5, 12.5, 16) == 65535
    assert cc.float_to_uint(0.0, -12.5, 12.5, 16) == 32767  # truncation, not rounding
    assert cc.uint_to_float(0, -18.0, 18.0, 12) == -18.0
    assert cc.uint_to_float(4095, -18.0, 18.0, 12) == 18.0
    with pytest.raises(CanProtocolError):
        cc.float_to_uint(math.nan, -1.0, 1.0, 12)


@given(commands)
def test_encode_equals_independent_reimplementation(cmd: cc.MitCommand) -> None:
    reference = _reference_pack(*cmd, R)
    assume(cc.parse_special(reference) is None)
    assert cc.encode_command(cmd, R) == reference


@given(commands)
def test_command_round_trip_within_one_lsb(cmd: cc.MitCommand) -> None:
    try:
        data = cc.encode_command(cmd, R)
    except CanProtocolError:
        assume(False)
    assert len(data) == 8
    back = cc.decode_command(data, R)
    for name, attr, lo, hi in (
        ("p", "p_des", R.p_min, R.p_max),
        ("v", "v_des", R.v_min, R.v_max),
        ("kp", "kp", R.kp_min, R.kp_max),
        ("kd", "kd", R.kd_min, R.kd_max),
        ("t", "t_ff", R.t_min, R.t_max),
    ):
        clamped = min(max(getattr(cmd, attr), lo), hi)
        # Truncation: decoded value is at or below the input, by less than one LSB.
        assert clamped - R.lsb(name) * (1 + 1e-9) <= getattr(back, attr) <= clamped + 1e-9


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("position", range(5))
def test_non_finite_command_is_never_packed(bad: float, position: int) -> None:
    values = [0.0, 0.0, 1.0, 0.1, 0.0]
    values[position] = bad
    with pytest.raises(CanProtocolError):
        cc.encode_command(cc.MitCommand(*values), R)


def test_non_finite_reply_raises() -> None:
    with pytest.raises(CanProtocolError):
        cc.encode_reply(cc.MitReply(1, 0.0, math.nan, 0.0, 25.0), R)
    with pytest.raises(CanProtocolError):
        cc.encode_reply(cc.MitReply(1, 0.0, 0.0, 0.0, math.inf), R)


def test_command_that_would_alias_a_special_frame_is_refused() -> None:
    # Every field at its maximum except torque a few LSB below: bytes FF*7 FC..FE.
    for t_lsb in (0xFFC, 0xFFD, 0xFFE):
        t_ff = cc.uint_to_float(t_lsb, R.t_min, R.t_max, 12) + 1e-9
        cmd = cc.MitCommand(R.p_max, R.v_max, R.kp_max, R.kd_max, t_ff)
        with pytest.raises(CanProtocolError, match="special"):
            cc.encode_command(cmd, R)
    # The all-maximum command itself is FF*8, which is not special.
    assert cc.encode_command(cc.MitCommand(12.5, 50, 500, 5, 18), R) == b"\xff" * 8


def test_zero_command_layout() -> None:
    data = cc.encode_command(cc.MitCommand(0.0, 0.0, 0.0, 0.0, 0.0), R)
    assert data == bytes([0x7F, 0xFF, 0x7F, 0xF0, 0x00, 0x00, 0x07, 0xFF])


@given(replies)
def test_reply_round_trip(reply: cc.MitReply) -> None:
    back = cc.decode_reply(cc.encode_reply(reply, R), R)
    assert back.motor_id == reply.motor_id
    assert back.error == reply.error
    assert back.temperature_c == round(reply.temperature_c)
    for attr, lo, hi, name in (
        ("position", R.p_min, R.p_max, "p"),
        ("velocity", R.v_min, R.v_max, "v"),
        ("torque", R.t_min, R.t_max, "t"),
    ):
        clamped = min(max(getattr(reply, attr), lo), hi)
        assert abs(getattr(back, attr) - clamped) <= R.lsb(name) * (1 + 1e-9)


def test_reply_rejects_bad_ids_and_codes() -> None:
    good = bytearray(cc.encode_reply(cc.MitReply(1, 0.0, 0.0, 0.0, 25.0), R))
    bad_code = bytes(good[:7]) + bytes([7])
    with pytest.raises(CanProtocolError, match="error code"):
        cc.decode_reply(bad_code, R)
    with pytest.raises(CanProtocolError, match="motor id"):
        cc.decode_reply(bytes([0]) + bytes(good[1:]), R)
    with pytest.raises(CanProtocolError, match="motor id"):
        cc.encode_reply(cc.MitReply(0x80, 0.0, 0.0, 0.0, 25.0), R)
    with pytest.raises(CanProtocolError):
        cc.decode_reply(bytes(good[:7]), R)
    assert cc.encode_reply(cc.MitReply(1, 0, 0, 0, -5.0), R)[6] == 0
    assert cc.encode_reply(cc.MitReply(1, 0, 0, 0, 400.0), R)[6] == 255


def test_mit_error_codes() -> None:
    assert [(e.name, e.value) for e in cc.MitError] == [
        ("NONE", 0),
        ("OVER_TEMPERATURE", 1),
        ("OVER_CURRENT", 2),
        ("OVER_VOLTAGE", 3),
        ("UNDER_VOLTAGE", 4),
        ("ENCODER", 5),
        ("PHASE_CURRENT_IMBALANCE", 6),
    ]


def test_parse_special() -> None:
    assert cc.parse_special(cc.ENTER_MOTOR_MODE) is cc.SpecialCommand.ENTER_MOTOR_MODE
    assert cc.parse_special(cc.EXIT_MOTOR_MODE) is cc.SpecialCommand.EXIT_MOTOR_MODE
    assert cc.parse_special(cc.SET_ZERO) is cc.SpecialCommand.SET_ZERO
    assert cc.parse_special(b"\xff" * 8) is None
    assert cc.parse_special(b"\xff" * 7) is None
    assert cc.parse_special(bytes(8)) is None
    for special in cc.SpecialCommand:
        assert cc.parse_special(cc.encode_special(special)) is special


# ----------------------------------------------------------------------------- ranges


def test_ranges_are_validated() -> None:
    with pytest.raises(CanProtocolError):
        cc.MitRanges(1, -1, -50, 50, 0, 500, 0, 5, -18, 18)
    with pytest.raises(CanProtocolError):
        cc.MitRanges(-12.5, 12.5, -50, 50, 0, 500, 0, math.inf, -18, 18)
    with pytest.raises(CanProtocolError):
        cc.MitRanges(-12.5, 12.5, -50, 50, 0, 0, 0, 5, -18, 18)
    assert isinstance(CanProtocolError("x"), DecodeError)


@given(st.floats(-25.64, 25.64))
def test_v2_ranges_use_their_own_velocity_scale(v: float) -> None:
    cmd = cc.MitCommand(0.0, v, 0.0, 0.0, 0.0)
    back = cc.decode_command(cc.encode_command(cmd, cc.AK80_9_V2), cc.AK80_9_V2)
    assert abs(back.v_des - v) <= cc.AK80_9_V2.lsb("v") * (1 + 1e-9)
    assert cc.AK80_9_V2.lsb("v") < cc.AK80_9_V1.lsb("v")


# ----------------------------------------------------------------------------- torque sensor


@given(
    sensor_id=st.integers(1, 0x7F),
    torque=st.floats(-327.68, 327.67),
    saturated=st.booleans(),
    fault=st.booleans(),
    counter=st.integers(0, 0xFFFF),
)
def test_torque_sensor_round_trip(
    sensor_id: int, torque: float, saturated: bool, fault: bool, counter: int
) -> None:
    reading = cc.TorqueSensorReading(sensor_id, torque, saturated, fault, counter)
    data = cc.encode_torque_sensor(reading)
    assert len(data) == 8 and data[6:] == b"\x00\x00"
    back = cc.decode_torque_sensor(data)
    assert back.sensor_id == sensor_id
    assert abs(back.torque_nm - torque) <= 0.005 + 1e-9
    assert (back.saturated, back.fault, back.counter) == (saturated, fault, counter)


def test_torque_sensor_layout_and_limits() -> None:
    data = cc.encode_torque_sensor(cc.TorqueSensorReading(2, -1.0, False, True, 0x1234))
    assert data == bytes([2, 0xFF, 0x9C, 0x02, 0x12, 0x34, 0, 0])
    assert cc.torque_sensor_arbitration_id(1) == 0x101
    assert cc.torque_sensor_arbitration_id(2) == 0x102
    huge = cc.decode_torque_sensor(cc.encode_torque_sensor(cc.TorqueSensorReading(1, 1e6)))
    assert huge.saturated and huge.torque_nm == pytest.approx(327.67)
    wrapped = cc.encode_torque_sensor(cc.TorqueSensorReading(1, 0.0, counter=0x10001))
    assert wrapped[4:6] == b"\x00\x01"
    with pytest.raises(CanProtocolError):
        cc.encode_torque_sensor(cc.TorqueSensorReading(1, math.nan))
    with pytest.raises(CanProtocolError, match="reserved"):
        cc.decode_torque_sensor(bytes([1, 0, 0, 0x04, 0, 0, 0, 0]))
    with pytest.raises(CanProtocolError, match="reserved"):
        cc.decode_torque_sensor(bytes([1, 0, 0, 0, 0, 0, 0, 1]))


# ----------------------------------------------------------------------------- classify


def test_classify_frames() -> None:
    cmd = cc.MitCommand(1.0, 0.0, 5.0, 0.1, 2.0)
    frame = cc.classify_frame(2, cc.encode_command(cmd, R), R)
    assert isinstance(frame, cc.MotorCommandFrame) and frame.motor_id == 2
    assert frame.command.t_ff == pytest.approx(2.0, abs=R.lsb("t"))
    special = cc.classify_frame(7, cc.SET_ZERO, R)
    assert special == cc.MotorSpecialFrame(7, cc.SpecialCommand.SET_ZERO)
    reply = cc.classify_frame(0, cc.encode_reply(cc.MitReply(3, 0, 0, 1.0, 30), R), R)
    assert isinstance(reply, cc.MitReply) and reply.motor_id == 3
    sensor = cc.classify_frame(0x102, cc.encode_torque_sensor(cc.TorqueSensorReading(2, 3.0)), R)
    assert isinstance(sensor, cc.TorqueSensorReading) and sensor.torque_nm == pytest.approx(3.0)


@pytest.mark.parametrize(
    ("arbitration_id", "data", "kwargs", "match"),
    [
        (1, bytes(7), {}, "DLC"),
        (1, bytes(9), {}, "DLC"),
        (1, bytes(8), {"is_extended_id": True}, "extended"),
        (1, bytes(8), {"is_remote_frame": True}, "remote"),
        (1, bytes(8), {"is_error_frame": True}, "error frame"),
        (0x80, bytes(8), {}, "unknown arbitration id"),
        (0x100, bytes(8), {}, "unknown arbitration id"),
        (0x200, bytes(8), {}, "unknown arbitration id"),
        (0x7FF, bytes(8), {}, "unknown arbitration id"),
        (0x000, bytes(8), {}, "motor id"),
        (0x101, bytes([2, 0, 0, 0, 0, 0, 0, 0]), {}, "carries sensor id"),
    ],
)
def test_classify_rejects_malformed(
    arbitration_id: int, data: bytes, kwargs: dict, match: str
) -> None:
    with pytest.raises(CanProtocolError, match=match):
        cc.classify_frame(arbitration_id, data, R, **kwargs)


# ----------------------------------------------------------------------------- DBC


def test_dbc_loads_and_describes_the_protocol() -> None:
    db = load_dbc()
    ids = sorted(m.frame_id for m in db.messages)
    assert ids == [0x000, 0x001, 0x002, 0x101, 0x102]
    for message in db.messages:
        assert message.length == 8 and not message.is_extended_frame
        assert message.comment
        for signal in message.signals:
            if signal.length > 1:
                assert signal.byte_order == "big_endian"
    command = db.get_message_by_frame_id(1)
    assert "FC" in command.comment and "FE" in command.comment
    assert command.get_signal_by_name("T_FF").unit == "N.m"


@given(commands, st.sampled_from([1, 2]))
@settings(max_examples=150)
def test_cantools_decodes_our_commands_like_we_do(cmd: cc.MitCommand, motor_id: int) -> None:
    try:
        data = cc.encode_command(cmd, R)
    except CanProtocolError:
        assume(False)
    theirs = load_dbc_cached().decode_message(motor_id, data, decode_choices=False)
    ours = cc.decode_command(data, R)
    for signal, attr, name in (
        ("P_DES", "p_des", "p"),
        ("V_DES", "v_des", "v"),
        ("KP", "kp", "kp"),
        ("KD", "kd", "kd"),
        ("T_FF", "t_ff", "t"),
    ):
        assert abs(theirs[signal] - getattr(ours, attr)) <= R.lsb(name)
        assert abs(theirs[signal] - getattr(ours, attr)) < 1e-9  # same linear map


@given(replies)
@settings(max_examples=150)
def test_cantools_decodes_our_replies_like_we_do(reply: cc.MitReply) -> None:
    data = cc.encode_reply(reply, R)
    theirs = load_dbc_cached().decode_message(0, data, decode_choices=False)
    ours = cc.decode_reply(data, R)
    assert theirs["MOTOR_ID"] == ours.motor_id
    assert theirs["ERROR"] == ours.error
    assert theirs["TEMPERATURE"] == ours.temperature_c
    assert abs(theirs["POSITION"] - ours.position) <= R.lsb("p")
    assert abs(theirs["VELOCITY"] - ours.velocity) <= R.lsb("v")
    assert abs(theirs["TORQUE"] - ours.torque) <= R.lsb("t")


@given(
    sensor_id=st.sampled_from([1, 2]),
    torque=st.floats(-40.0, 40.0),
    saturated=st.booleans(),
    fault=st.booleans(),
    counter=st.integers(0, 0xFFFF),
)
def test_cantools_decodes_our_sensor_frames_like_we_do(
    sensor_id: int, torque: float, saturated: bool, fault: bool, counter: int
) -> None:
    reading = cc.TorqueSensorReading(sensor_id, torque, saturated, fault, counter)
    data = cc.encode_torque_sensor(reading)
    theirs = load_dbc_cached().decode_message(0x100 + sensor_id, data, decode_choices=False)
    ours = cc.decode_torque_sensor(data)
    assert theirs["SENSOR_ID"] == ours.sensor_id
    assert theirs["TORQUE"] == pytest.approx(ours.torque_nm, abs=1e-9)
    assert (theirs["SATURATED"], theirs["FAULT"]) == (ours.saturated, ours.fault)
    assert theirs["COUNTER"] == ours.counter and theirs["RESERVED"] == 0


_DB = None


def load_dbc_cached():  # noqa: ANN201 - test helper
    global _DB
    if _DB is None:
        _DB = load_dbc()
    return _DB


# ----------------------------------------------------------------------------- speed


def test_encode_plus_decode_is_fast() -> None:
    cmd = cc.MitCommand(0.3, -1.2, 20.0, 0.5, 4.0)
    reply = cc.MitReply(1, 0.3, -1.2, 4.0, 30.0)
    # Best of many short runs: the minimum filters out other processes on a busy machine.
    number = 200

    def command_pair() -> None:
        cc.decode_command(cc.encode_command(cmd, R), R)

    def reply_pair() -> None:
        cc.decode_reply(cc.encode_reply(reply, R), R)

    for pair in (command_pair, reply_pair):
        best = min(timeit.repeat(pair, number=number, repeat=30)) / number
        assert best < 20e-6, f"{pair.__name__} took {best * 1e6:.1f} µs"


# ----------------------------------------------------------------------------- bus


def test_remote_server_command_is_loopback_only() -> None:
    import sys

    from exolink.can_bus import remote_channel_url, remote_server_command

    for server, module in (("exo-relay", "deploy.can_relay"), ("python-can-remote", "can_remote")):
        assert remote_server_command(54701, server=server) == [
            sys.executable, "-m", module, "-i", "virtual", "-c", "exo",
            "-H", "127.0.0.1", "-p", "54701",
        ]  # fmt: skip
    assert remote_server_command(54701)[2] == "deploy.can_relay"
    assert remote_server_command(1234, channel="other")[6] == "other"
    with pytest.raises(ConfigError, match="unknown CAN server"):
        remote_server_command(1234, server="socketcand")
    assert remote_channel_url(1234) == "ws://127.0.0.1:1234/"
    with pytest.raises(ConfigError):
        remote_server_command(0)
    with pytest.raises(ConfigError):
        remote_server_command(70000)


def test_open_bus_refuses_multicast_and_unknown_interfaces() -> None:
    import can.interfaces

    from exolink.can_bus import open_bus
    from exolink.config import CanConfig

    # python-can's own IP-multicast backend, looked up rather than spelled out.
    multicast = [name for name in can.interfaces.BACKENDS if "multicast" in name]
    assert multicast
    for name in multicast:
        with pytest.raises(ValueError):
            CanConfig(interface=name)
    sneaky = CanConfig.model_construct(interface=multicast[0], channel="239.0.0.1")
    with pytest.raises(ConfigError, match="forbidden"):
        open_bus(sneaky)
    with pytest.raises(ConfigError, match="not available"):
        open_bus(CanConfig(interface="no_such_interface", channel="x"))


def test_open_bus_reports_an_absent_remote_server() -> None:
    from exolink.can_bus import CanBusError, open_bus
    from exolink.config import CanConfig

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]  # nothing listens here once the probe is closed
    with pytest.raises(CanBusError, match="cannot open CAN bus"):
        open_bus(CanConfig(interface="remote", channel=f"ws://127.0.0.1:{port}/"))


def test_open_bus_round_trip_through_a_loopback_remote_server() -> None:
    from can_remote.server import RemoteServer

    from exolink.can_bus import open_bus, remote_channel_url
    from exolink.config import CanConfig

    server = RemoteServer("127.0.0.1", 0, channel="exo-unit-test", interface="virtual")
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        config = CanConfig(interface="remote", channel=remote_channel_url(server.server_port))
        with open_bus(config) as host, open_bus(config) as motor:
            data = cc.encode_command(cc.MitCommand(0.1, 0.0, 5.0, 0.1, 1.0), R)
            host.send(can.Message(arbitration_id=1, data=data, is_extended_id=False))
            received = motor.recv(timeout=5.0)
            assert received is not None
            frame = cc.classify_frame(received.arbitration_id, bytes(received.data), R)
            assert isinstance(frame, cc.MotorCommandFrame)
            assert frame.command == cc.decode_command(data, R)
            assert host.recv(timeout=0.05) is None  # no echo of our own frames by default
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5.0)
