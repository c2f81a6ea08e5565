"""MIT mini-cheetah motor protocol (as spoken by T-motor AK80-9) and our torque-sensor frame.

Pure bytes <-> message functions; no python-can, no cantools, no I/O. The hot path is
plain integer arithmetic so that an encode + decode pair costs a few microseconds.

Float packing follows the STM32 firmware exactly (``int((clamp(x) - min) * (2^bits - 1) /
span)``; truncation, not rounding), so frames we build decode in the real firmware to the
same LSB the firmware itself would produce. Out-of-range values are clamped, as every
host driver and the firmware do; callers that must not be clamped check limits *before*
encoding (the torque service's safety layer does). NaN and infinities are never sent.

Frame map (standard 11-bit ids only):

* ``0x001..0x07F``  MIT command or special frame, arbitration id = motor id, DLC 8.
* ``0x000``         MIT reply, data[0] = motor id (mini-cheetah firmware with CAN master id 0);
                    DLC 8, or 6 from the original firmware (no temperature / error).
* ``0x101..0x17F``  torque sensor reading of the sensor mounted on motor ``id - 0x100``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum, IntEnum
from typing import NamedTuple

from exolink.errors import CanProtocolError

# A CAN frame as a bus hands it over without a python-can Message: (arbitration id,
# flags, data, time stamp). The flag bits are those of exo-loopback's datagram header;
# 0 is a classic data frame with a standard id, the only kind the MIT protocol uses.
RawFrame = tuple[int, int, bytes, float]
EXTENDED, REMOTE, ERROR, FD, BRS, ESI = 0x01, 0x02, 0x04, 0x08, 0x10, 0x20

DLC = 8
MAX_MOTOR_ID = 0x7F
REPLY_ARBITRATION_ID = 0x000
TORQUE_SENSOR_BASE_ID = 0x100
TORQUE_SENSOR_LSB_NM = 0.01

_P_BITS, _V_BITS, _KP_BITS, _KD_BITS, _T_BITS = 16, 12, 12, 12, 12
_U16_MAX = (1 << 16) - 1
_U12_MAX = (1 << 12) - 1
_STATUS_SATURATED = 0x01
_STATUS_FAULT = 0x02
_STATUS_KNOWN_BITS = _STATUS_SATURATED | _STATUS_FAULT


# --------------------------------------------------------------------------------------
# Ranges
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MitRanges:
    """Physical range of each packed field; they differ between firmware versions."""

    p_min: float
    p_max: float
    v_min: float
    v_max: float
    kp_min: float
    kp_max: float
    kd_min: float
    kd_max: float
    t_min: float
    t_max: float
    # Precomputed unit-per-LSB factors keep the decode hot path lean.
    _scales: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _spans: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pairs = {
            "p": (self.p_min, self.p_max),
            "v": (self.v_min, self.v_max),
            "kp": (self.kp_min, self.kp_max),
            "kd": (self.kd_min, self.kd_max),
            "t": (self.t_min, self.t_max),
        }
        for name, (lo, hi) in pairs.items():
            if not (isinstance(lo, int | float) and isinstance(hi, int | float)):
                raise CanProtocolError(f"MIT range {name}: bounds must be numbers")
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise CanProtocolError(f"MIT range {name}: bounds must be finite, got {lo}, {hi}")
            if not hi > lo:
                raise CanProtocolError(f"MIT range {name}: max {hi} must exceed min {lo}")
        spans = (
            self.p_max - self.p_min,
            self.v_max - self.v_min,
            self.kp_max - self.kp_min,
            self.kd_max - self.kd_min,
            self.t_max - self.t_min,
        )
        maxima = (_U16_MAX, _U12_MAX, _U12_MAX, _U12_MAX, _U12_MAX)
        object.__setattr__(self, "_spans", spans)
        object.__setattr__(
            self, "_scales", tuple(s / m for m, s in zip(maxima, spans, strict=True))
        )

    def lsb(self, name: str) -> float:
        """Size of one LSB of field ``name`` (``p``, ``v``, ``kp``, ``kd`` or ``t``)."""
        index = ("p", "v", "kp", "kd", "t").index(name)
        return self._scales[index]


# Mini-cheetah-style AK80-9 firmware (and TMotorCANControl's AK80-9 table).
AK80_9_V1 = MitRanges(-12.5, 12.5, -50.0, 50.0, 0.0, 500.0, 0.0, 5.0, -18.0, 18.0)
# Firmware variants that use the data-sheet velocity range instead; check your unit.
AK80_9_V2 = MitRanges(-12.5, 12.5, -25.64, 25.64, 0.0, 500.0, 0.0, 5.0, -18.0, 18.0)


def float_to_uint(x: float, x_min: float, x_max: float, bits: int) -> int:
    """The firmware packing rule: clamp, then truncate ``(x - min) * (2^bits - 1) / span``."""
    if not math.isfinite(x):
        raise CanProtocolError(f"cannot pack non-finite value {x!r}")
    if x < x_min:
        x = x_min
    elif x > x_max:
        x = x_max
    return int((x - x_min) * ((1 << bits) - 1) / (x_max - x_min))


def uint_to_float(u: int, x_min: float, x_max: float, bits: int) -> float:
    """The firmware unpacking rule: ``u * span / (2^bits - 1) + min`` (linear, exact ends)."""
    return u * (x_max - x_min) / ((1 << bits) - 1) + x_min


def _pack(x: float, lo: float, hi: float, top: int, span: float) -> int:
    # float_to_uint with the finiteness test done by the caller (once per frame).
    return int(((lo if x < lo else hi if x > hi else x) - lo) * top / span)


def _all_finite(a: float, b: float, c: float, d: float, e: float = 0.0) -> bool:
    # x - x is 0.0 for finite x and NaN for NaN/inf, and NaN fails ==; no call per value.
    return (a - a) + (b - b) + (c - c) + (d - d) + (e - e) == 0.0


# --------------------------------------------------------------------------------------
# Special frames
# --------------------------------------------------------------------------------------


class SpecialCommand(Enum):
    ENTER_MOTOR_MODE = 0xFC
    EXIT_MOTOR_MODE = 0xFD
    SET_ZERO = 0xFE


ENTER_MOTOR_MODE = bytes([0xFF] * 7 + [0xFC])
EXIT_MOTOR_MODE = bytes([0xFF] * 7 + [0xFD])
SET_ZERO = bytes([0xFF] * 7 + [0xFE])
_SPECIAL_PREFIX = bytes([0xFF] * 7)
_SPECIAL_BY_LAST = {s.value: s for s in SpecialCommand}


def encode_special(special: SpecialCommand) -> bytes:
    return _SPECIAL_PREFIX + bytes((special.value,))


def parse_special(data: bytes | bytearray) -> SpecialCommand | None:
    """The special command these bytes spell, or None if they are an ordinary command.

    The firmware checks for special frames *before* unpacking a command, so a command
    whose packed bytes happen to equal one of these patterns is a special frame.
    """
    if len(data) != DLC or data[:7] != _SPECIAL_PREFIX:
        return None
    return _SPECIAL_BY_LAST.get(data[7])


# --------------------------------------------------------------------------------------
# Commands
# --------------------------------------------------------------------------------------


class MitCommand(NamedTuple):
    """One MIT-mode set-point, output side: τ = kp(p_des − p) + kd(v_des − v) + t_ff."""

    p_des: float
    v_des: float
    kp: float
    kd: float
    t_ff: float


def encode_command(cmd: MitCommand, ranges: MitRanges) -> bytes:
    """Pack a command into the 8 data bytes of a command frame (firmware rule, clamped)."""
    p_des, v_des, kp_des, kd_des, t_ff = cmd
    if not _all_finite(p_des, v_des, kp_des, kd_des, t_ff):
        raise CanProtocolError(f"cannot pack non-finite command {cmd}")
    r = ranges
    s = r._spans
    p = _pack(p_des, r.p_min, r.p_max, _U16_MAX, s[0])
    v = _pack(v_des, r.v_min, r.v_max, _U12_MAX, s[1])
    kp = _pack(kp_des, r.kp_min, r.kp_max, _U12_MAX, s[2])
    kd = _pack(kd_des, r.kd_min, r.kd_max, _U12_MAX, s[3])
    t = _pack(t_ff, r.t_min, r.t_max, _U12_MAX, s[4])
    data = bytes(
        (
            p >> 8,
            p & 0xFF,
            v >> 4,
            ((v & 0xF) << 4) | (kp >> 8),
            kp & 0xFF,
            kd >> 4,
            ((kd & 0xF) << 4) | (t >> 8),
            t & 0xFF,
        )
    )
    if data[7] in _SPECIAL_BY_LAST and data[:7] == _SPECIAL_PREFIX:
        # Every field at its maximum: the firmware would read this as enter/exit/zero.
        raise CanProtocolError(f"command {cmd} packs to the special frame {data.hex()}; refusing")
    return data


def decode_command(data: bytes | bytearray, ranges: MitRanges) -> MitCommand:
    """Unpack a command frame's data (what the firmware does on receipt)."""
    if len(data) != DLC:
        raise CanProtocolError(f"MIT command needs {DLC} data bytes, got {len(data)}")
    s = ranges._spans
    p = (data[0] << 8) | data[1]
    v = (data[2] << 4) | (data[3] >> 4)
    kp = ((data[3] & 0xF) << 8) | data[4]
    kd = (data[5] << 4) | (data[6] >> 4)
    t = ((data[6] & 0xF) << 8) | data[7]
    return MitCommand(
        # Same operation order as uint_to_float, so results are bit-identical to it.
        p_des=p * s[0] / _U16_MAX + ranges.p_min,
        v_des=v * s[1] / _U12_MAX + ranges.v_min,
        kp=kp * s[2] / _U12_MAX + ranges.kp_min,
        kd=kd * s[3] / _U12_MAX + ranges.kd_min,
        t_ff=t * s[4] / _U12_MAX + ranges.t_min,
    )


# --------------------------------------------------------------------------------------
# Replies
# --------------------------------------------------------------------------------------


class MitError(IntEnum):
    NONE = 0
    OVER_TEMPERATURE = 1
    OVER_CURRENT = 2
    OVER_VOLTAGE = 3
    UNDER_VOLTAGE = 4
    ENCODER = 5
    PHASE_CURRENT_IMBALANCE = 6


class MitReply(NamedTuple):
    """A motor's state report; torque is k_t·n·(measured current), output side.

    ``temperature_c`` and ``error`` are None only for the 6-byte reply of the original
    mini-cheetah firmware, which does not report them (never a made-up 25 °C / "no error").
    """

    motor_id: int
    position: float
    velocity: float
    torque: float
    temperature_c: float | None
    error: MitError | None = MitError.NONE


REPLY_DLC_SHORT = 6  # original mini-cheetah firmware: no temperature, no error byte


_ERRORS_BY_CODE = tuple(MitError)


def _check_motor_id(motor_id: int) -> None:
    if not (type(motor_id) is int and 1 <= motor_id <= MAX_MOTOR_ID):
        raise CanProtocolError(f"motor id must be 1..{MAX_MOTOR_ID}, got {motor_id!r}")


def encode_reply(reply: MitReply, ranges: MitRanges) -> bytes:
    """Pack a reply like the firmware (torque uses the T range; temperature whole °C).

    With ``temperature_c`` and ``error`` both None the 6-byte mini-cheetah reply is built.
    """
    _check_motor_id(reply.motor_id)
    short = reply.temperature_c is None
    if short != (reply.error is None):
        raise CanProtocolError("a reply has both temperature and error, or neither (6-byte form)")
    temperature_c = 0.0 if short else reply.temperature_c
    if not _all_finite(reply.position, reply.velocity, reply.torque, temperature_c):
        raise CanProtocolError(f"cannot pack non-finite reply {reply}")
    r = ranges
    s = r._spans
    p = _pack(reply.position, r.p_min, r.p_max, _U16_MAX, s[0])
    v = _pack(reply.velocity, r.v_min, r.v_max, _U12_MAX, s[1])
    i = _pack(reply.torque, r.t_min, r.t_max, _U12_MAX, s[4])
    head = (reply.motor_id, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (i >> 8), i & 0xFF)
    if short:
        return bytes(head)
    error = reply.error if type(reply.error) is MitError else MitError(reply.error)
    return bytes((*head, min(255, max(0, round(temperature_c))), error))


def decode_reply(data: bytes | bytearray, ranges: MitRanges) -> MitReply:
    """Unpack a reply frame's data (8 bytes, or the 6-byte mini-cheetah form).

    Unknown error codes and bad motor ids raise.
    """
    size = len(data)
    if size != DLC and size != REPLY_DLC_SHORT:
        raise CanProtocolError(f"MIT reply needs {DLC} (or {REPLY_DLC_SHORT}) bytes, got {size}")
    motor_id = data[0]
    _check_motor_id(motor_id)
    if size == DLC:
        if data[7] >= len(_ERRORS_BY_CODE):
            raise CanProtocolError(f"MIT reply from motor {motor_id}: unknown error code {data[7]}")
        error: MitError | None = _ERRORS_BY_CODE[data[7]]
        temperature_c: float | None = float(data[6])
    else:
        error = temperature_c = None
    s = ranges._spans
    p = (data[1] << 8) | data[2]
    v = (data[3] << 4) | (data[4] >> 4)
    i = ((data[4] & 0xF) << 8) | data[5]
    return MitReply(
        motor_id=motor_id,
        position=p * s[0] / _U16_MAX + ranges.p_min,
        velocity=v * s[1] / _U12_MAX + ranges.v_min,
        torque=i * s[4] / _U12_MAX + ranges.t_min,
        temperature_c=temperature_c,
        error=error,
    )


# --------------------------------------------------------------------------------------
# Torque sensor
# --------------------------------------------------------------------------------------


class TorqueSensorReading(NamedTuple):
    """The interface torque τ_a measured between actuator and shank frame."""

    sensor_id: int
    torque_nm: float
    saturated: bool = False
    fault: bool = False
    counter: int = 0


def torque_sensor_arbitration_id(motor_id: int) -> int:
    _check_motor_id(motor_id)
    return TORQUE_SENSOR_BASE_ID + motor_id


def encode_torque_sensor(reading: TorqueSensorReading) -> bytes:
    """int16 big-endian torque in 0.01 N·m, status bits, uint16 rolling counter."""
    _check_motor_id(reading.sensor_id)
    if not math.isfinite(reading.torque_nm):
        raise CanProtocolError(f"cannot pack non-finite torque {reading.torque_nm!r}")
    raw = round(reading.torque_nm / TORQUE_SENSOR_LSB_NM)
    # Values beyond int16 cannot be represented; that is by definition saturation.
    saturated = reading.saturated
    if raw > 32767:
        raw, saturated = 32767, True
    elif raw < -32768:
        raw, saturated = -32768, True
    raw &= 0xFFFF
    status = (_STATUS_SATURATED if saturated else 0) | (_STATUS_FAULT if reading.fault else 0)
    counter = reading.counter & 0xFFFF
    return bytes(
        (reading.sensor_id, raw >> 8, raw & 0xFF, status, counter >> 8, counter & 0xFF, 0, 0)
    )


def decode_torque_sensor(data: bytes | bytearray) -> TorqueSensorReading:
    if len(data) != DLC:
        raise CanProtocolError(f"torque sensor frame needs {DLC} data bytes, got {len(data)}")
    sensor_id = data[0]
    _check_motor_id(sensor_id)
    status = data[3]
    if status & ~_STATUS_KNOWN_BITS:
        raise CanProtocolError(
            f"torque sensor {sensor_id}: reserved status bits set ({status:#04x})"
        )
    if data[6] or data[7]:
        raise CanProtocolError(f"torque sensor {sensor_id}: reserved bytes 6-7 must be zero")
    raw = (data[1] << 8) | data[2]
    if raw & 0x8000:
        raw -= 0x10000
    return TorqueSensorReading(
        sensor_id=sensor_id,
        torque_nm=raw * TORQUE_SENSOR_LSB_NM,
        saturated=bool(status & _STATUS_SATURATED),
        fault=bool(status & _STATUS_FAULT),
        counter=(data[4] << 8) | data[5],
    )


# --------------------------------------------------------------------------------------
# Classification of any frame seen on the bus
# --------------------------------------------------------------------------------------


class MotorCommandFrame(NamedTuple):
    motor_id: int
    command: MitCommand


class MotorSpecialFrame(NamedTuple):
    motor_id: int
    special: SpecialCommand


Frame = MotorCommandFrame | MotorSpecialFrame | MitReply | TorqueSensorReading


def classify_frame(
    arbitration_id: int,
    data: bytes | bytearray,
    ranges: MitRanges,
    *,
    is_extended_id: bool = False,
    is_remote_frame: bool = False,
    is_error_frame: bool = False,
) -> Frame:
    """Decode any frame of our protocol, or raise CanProtocolError saying why it is not one."""
    if is_error_frame:
        raise CanProtocolError("CAN error frame")
    if is_remote_frame:
        raise CanProtocolError(f"remote frame on id {arbitration_id:#x} is not in the protocol")
    if is_extended_id:
        raise CanProtocolError(f"extended id {arbitration_id:#x}: the protocol uses 11-bit ids")
    if len(data) != DLC and not (
        arbitration_id == REPLY_ARBITRATION_ID and len(data) == REPLY_DLC_SHORT
    ):
        raise CanProtocolError(f"id {arbitration_id:#x}: DLC must be {DLC}, got {len(data)}")
    if 1 <= arbitration_id <= MAX_MOTOR_ID:
        if data[0] == 0xFF:
            special = parse_special(data)
            if special is not None:
                return MotorSpecialFrame(arbitration_id, special)
        return MotorCommandFrame(arbitration_id, decode_command(data, ranges))
    if arbitration_id == REPLY_ARBITRATION_ID:
        return decode_reply(data, ranges)
    if TORQUE_SENSOR_BASE_ID < arbitration_id <= TORQUE_SENSOR_BASE_ID + MAX_MOTOR_ID:
        reading = decode_torque_sensor(data)
        if reading.sensor_id != arbitration_id - TORQUE_SENSOR_BASE_ID:
            raise CanProtocolError(
                f"torque sensor frame {arbitration_id:#x} carries sensor id {reading.sensor_id}"
            )
        return reading
    raise CanProtocolError(f"unknown arbitration id {arbitration_id:#x}")
