"""Message schemas: fixed little-endian struct layouts with a common header.

Why fixed structs and not protobuf or JSON: every message on the hot path is a
handful of numbers at 500–1000 Hz; a fixed layout is ~30–60 bytes, costs a few
microseconds to pack in Python, needs no code generation, and is trivial to
read from C on a microcontroller or from any language with a struct reader.
The layouts are the schema: ``docs/messages.md`` lists them byte by byte.

Every payload starts with the same 24-byte header::

    uint16 schema_id | uint8 version | uint8 flags | uint32 seq | int64 stamp_ns | int64 origin_ns

``stamp_ns`` is the publisher's wall-clock (``time.time_ns``) send time and
``origin_ns`` the send time of the IMU sample the message was computed from, so
any subscriber can reconstruct the latency of every hop without extra topics.

Decoding validates length, schema, version, enumerations and value ranges and
raises :class:`~exolink.errors.DecodeError`; callers count and drop such payloads.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import asdict, dataclass, field, fields
from enum import IntEnum
from typing import Any, ClassVar, TypeVar

from exolink.errors import DecodeError

HEADER = struct.Struct("<HBBIqq")
HEADER_SIZE = HEADER.size

SIDES = ("left", "right", "center")
SEGMENTS = ("thigh", "shank", "pelvis")


class GaitState(IntEnum):
    WALKING = 0
    STANDING = 1
    UNKNOWN = 2


class PhaseSource(IntEnum):
    """The sensors behind a phase estimate (PhaseEstimate version 2)."""

    UNKNOWN = 0  # a version-1 estimate, made before the field existed
    THIGH_SHANK = 1
    THIGH = 2  # the thigh-only network: the leg's shank IMU is lost, or it has none
    SHANK = 3
    NONE = 4  # no usable IMU: the phase is held with confidence 0


class AssistState(IntEnum):
    """Safety state of the torque service, as published in torque messages."""

    DISABLED = 0
    CALIBRATING = 1
    STANDBY = 2
    ASSIST = 3
    FAULT = 4


def _side_code(side: str) -> int:
    try:
        return SIDES.index(side)
    except ValueError:
        raise DecodeError(f"unknown side {side!r}") from None


def _side_name(code: int) -> str:
    if code >= len(SIDES):
        raise DecodeError(f"side code {code} out of range")
    return SIDES[code]


def _require_finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise DecodeError(f"{name} is not finite: {value!r}")


@dataclass(frozen=True, slots=True)
class Message:
    """Base of every hot-path message. Subclasses define ``_BODY`` and the body fields."""

    SCHEMA_ID: ClassVar[int] = 0
    VERSION: ClassVar[int] = 1
    # Older versions whose body this class still reads (the same layout, less meaning):
    # recordings made before a version change stay readable.
    READS_VERSIONS: ClassVar[tuple[int, ...]] = ()
    # Those of them whose body was shorter (fields appended since); the rest share _BODY.
    OLDER_BODIES: ClassVar[dict[int, struct.Struct]] = {}
    _BODY: ClassVar[struct.Struct]

    seq: int = field(default=0, kw_only=True)
    stamp_ns: int = field(default=0, kw_only=True)
    origin_ns: int = field(default=0, kw_only=True)
    flags: int = field(default=0, kw_only=True)

    # --- subclass hooks -------------------------------------------------
    def _body_values(self) -> tuple[Any, ...]:
        raise NotImplementedError

    @classmethod
    def _from_body(cls, values: tuple[Any, ...], header: dict[str, int]) -> Message:
        raise NotImplementedError

    def validate(self) -> None:
        """Raise DecodeError if a field is out of its documented range."""

    # --- public API -----------------------------------------------------
    def encode(self) -> bytes:
        return self.encode_with(self.seq, self.stamp_ns, self.origin_ns)

    def encode_with(self, seq: int, stamp_ns: int, origin_ns: int) -> bytes:
        """Encode with a publisher's header values, without building a new message."""
        return HEADER.pack(
            self.SCHEMA_ID,
            self.VERSION,
            self.flags,
            seq & 0xFFFFFFFF,
            stamp_ns,
            origin_ns,
        ) + self._BODY.pack(*self._body_values())

    @classmethod
    def body_layout(cls, version: int) -> struct.Struct:
        """The body of ``version`` (an older one may be shorter: fields added since)."""
        return cls.OLDER_BODIES.get(version, cls._BODY)

    @classmethod
    def decode(cls: type[M], payload: bytes) -> M:
        version = payload[2] if len(payload) >= HEADER_SIZE else cls.VERSION
        body = cls.body_layout(version)
        expected = HEADER_SIZE + body.size
        if len(payload) != expected:
            raise DecodeError(
                f"{cls.__name__}: payload is {len(payload)} bytes, expected {expected}"
            )
        schema_id, version, flags, seq, stamp_ns, origin_ns = HEADER.unpack_from(payload)
        if schema_id != cls.SCHEMA_ID:
            raise DecodeError(f"{cls.__name__}: schema id {schema_id}, expected {cls.SCHEMA_ID}")
        if version != cls.VERSION and version not in cls.READS_VERSIONS:
            raise DecodeError(f"{cls.__name__}: unsupported version {version}")
        header = {"seq": seq, "stamp_ns": stamp_ns, "origin_ns": origin_ns, "flags": flags}
        try:
            message = cls._from_body(body.unpack_from(payload, HEADER_SIZE), header)
        except (ValueError, IndexError) as exc:
            raise DecodeError(f"{cls.__name__}: {exc}") from exc
        message.validate()
        return message  # type: ignore[return-value]

    def with_header(self: M, *, seq: int, stamp_ns: int, origin_ns: int | None = None) -> M:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values.update(
            seq=seq, stamp_ns=stamp_ns, origin_ns=stamp_ns if origin_ns is None else origin_ns
        )
        return type(self)(**values)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


M = TypeVar("M", bound=Message)


@dataclass(frozen=True, slots=True)
class ImuSample(Message):
    """One IMU reading in its sensor frame (docs/frames.md). NaN marks a sensor fault."""

    SCHEMA_ID: ClassVar[int] = 1
    _BODY: ClassVar[struct.Struct] = struct.Struct("<BBd3f3f")

    side: str = "right"
    segment: str = "thigh"
    sim_time_s: float = 0.0
    gyro: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def _body_values(self) -> tuple[Any, ...]:
        return (
            _side_code(self.side),
            SEGMENTS.index(self.segment),
            self.sim_time_s,
            *self.gyro,
            *self.accel,
        )

    @classmethod
    def _from_body(cls, v: tuple[Any, ...], header: dict[str, int]) -> ImuSample:
        if v[1] >= len(SEGMENTS):
            raise DecodeError(f"segment code {v[1]} out of range")
        return cls(
            side=_side_name(v[0]),
            segment=SEGMENTS[v[1]],
            sim_time_s=v[2],
            gyro=(v[3], v[4], v[5]),
            accel=(v[6], v[7], v[8]),
            **header,
        )

    def validate(self) -> None:
        _require_finite("sim_time_s", self.sim_time_s)


# The sensors of one IMU frame, in their order on the wire (ImuFrame).
IMU_SENSORS: tuple[tuple[str, str], ...] = (
    ("left", "thigh"),
    ("left", "shank"),
    ("right", "thigh"),
    ("right", "shank"),
    ("center", "pelvis"),
)
_NAN6 = (math.nan,) * 6


@dataclass(frozen=True, slots=True)
class ImuFrame(Message):
    """Every IMU of one sampling instant in one message (sensor frames, docs/frames.md).

    One message per sample instead of one per sensor: a message costs its publisher and
    every reader a wake-up, which on a small board is most of its price
    (docs/performance.md). ``present`` has bit ``k`` set when sensor ``IMU_SENSORS[k]``
    delivered a reading at this instant (a dropout clears it); a reading that came but
    is faulty is NaN, as in ``ImuSample``. ``readings`` holds one (gyro xyz [rad/s],
    accel xyz [m/s²]) sextuple per sensor, NaN where absent.
    """

    SCHEMA_ID: ClassVar[int] = 6
    _BODY: ClassVar[struct.Struct] = struct.Struct("<dB30f")

    sim_time_s: float = 0.0
    present: int = 0
    readings: tuple[tuple[float, ...], ...] = (_NAN6,) * 5

    @classmethod
    def from_sensors(
        cls, sim_time_s: float, sensors: dict[tuple[str, str], tuple[Any, Any]]
    ) -> ImuFrame:
        """Build from ``{(side, segment): (gyro, accel)}``; sensors not given are absent."""
        present = 0
        readings = []
        for k, channel in enumerate(IMU_SENSORS):
            reading = sensors.get(channel)
            if reading is None:
                readings.append(_NAN6)
            else:
                present |= 1 << k
                gyro, accel = reading
                readings.append((*gyro, *accel))
        return cls(sim_time_s=sim_time_s, present=present, readings=tuple(readings))

    def reading(
        self, side: str, segment: str
    ) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
        """(gyro, accel) of one sensor, or None when it delivered nothing at this instant."""
        k = IMU_SENSORS.index((side, segment))
        if not self.present >> k & 1:
            return None
        r = self.readings[k]
        return (r[0], r[1], r[2]), (r[3], r[4], r[5])

    def to_dict(self) -> dict[str, Any]:
        """Named columns per sensor (``right_thigh_gyro`` …), NaN where absent."""
        tree: dict[str, Any] = {
            "seq": self.seq,
            "stamp_ns": self.stamp_ns,
            "origin_ns": self.origin_ns,
            "flags": self.flags,
            "sim_time_s": self.sim_time_s,
            "present": self.present,
        }
        for (side, segment), r in zip(IMU_SENSORS, self.readings, strict=True):
            tree[f"{side}_{segment}_gyro"] = list(r[:3])
            tree[f"{side}_{segment}_accel"] = list(r[3:])
        return tree

    def _body_values(self) -> tuple[Any, ...]:
        r = self.readings
        return (self.sim_time_s, self.present, *r[0], *r[1], *r[2], *r[3], *r[4])

    @classmethod
    def _from_body(cls, v: tuple[Any, ...], header: dict[str, int]) -> ImuFrame:
        return cls(
            sim_time_s=v[0],
            present=v[1],
            readings=tuple(v[2 + 6 * k : 8 + 6 * k] for k in range(5)),
            **header,
        )

    def validate(self) -> None:
        _require_finite("sim_time_s", self.sim_time_s)
        if self.present >> len(IMU_SENSORS):
            raise DecodeError(f"present mask {self.present:#x} names unknown sensors")
        if len(self.readings) != len(IMU_SENSORS) or any(len(r) != 6 for r in self.readings):
            raise DecodeError("an IMU frame holds 5 readings of 6 values")


@dataclass(frozen=True, slots=True)
class PhaseEstimate(Message):
    """A gait-phase estimate for one leg. Phase is always finite and in [0, 100).

    ``source`` says which sensors the estimate came from: a leg whose shank IMU is lost
    runs on its thigh alone (services/phase/sensor_fallback.py)."""

    SCHEMA_ID: ClassVar[int] = 2
    # 2: ``source`` appended; a version-1 estimate decodes with source UNKNOWN.
    VERSION: ClassVar[int] = 2
    READS_VERSIONS: ClassVar[tuple[int, ...]] = (1,)
    OLDER_BODIES: ClassVar[dict[int, struct.Struct]] = {1: struct.Struct("<BBffdI")}
    _BODY: ClassVar[struct.Struct] = struct.Struct("<BBffdIB")

    side: str = "right"
    state: GaitState = GaitState.WALKING
    phase_pct: float = 0.0
    confidence: float = 1.0
    sim_time_s: float = 0.0
    imu_seq: int = 0
    source: PhaseSource = PhaseSource.UNKNOWN

    def _body_values(self) -> tuple[Any, ...]:
        return (
            _side_code(self.side),
            int(self.state),
            self.phase_pct,
            self.confidence,
            self.sim_time_s,
            self.imu_seq & 0xFFFFFFFF,
            int(self.source),
        )

    @classmethod
    def _from_body(cls, v: tuple[Any, ...], header: dict[str, int]) -> PhaseEstimate:
        return cls(
            side=_side_name(v[0]),
            state=GaitState(v[1]),
            phase_pct=v[2],
            confidence=v[3],
            sim_time_s=v[4],
            imu_seq=v[5],
            source=PhaseSource(v[6]) if len(v) > 6 else PhaseSource.UNKNOWN,
            **header,
        )

    def validate(self) -> None:
        _require_finite("phase_pct", self.phase_pct)
        if not 0.0 <= self.phase_pct < 100.0:
            raise DecodeError(f"phase_pct {self.phase_pct} outside [0, 100)")
        _require_finite("confidence", self.confidence)
        if not 0.0 <= self.confidence <= 1.0:
            raise DecodeError(f"confidence {self.confidence} outside [0, 1]")
        if self.side == "center":
            raise DecodeError("phase estimates are per leg")


@dataclass(frozen=True, slots=True)
class GaitTruth(Message):
    """Simulation ground truth for one leg. ``phase_pct`` is NaN exactly when not walking."""

    SCHEMA_ID: ClassVar[int] = 3
    _BODY: ClassVar[struct.Struct] = struct.Struct("<BBffffdiB")

    side: str = "right"
    walking: bool = True
    phase_pct: float = 0.0
    knee_angle_rad: float = 0.0
    knee_velocity_rad_s: float = 0.0
    thigh_angle_rad: float = 0.0
    sim_time_s: float = 0.0
    stride_index: int = 0
    heel_strike: bool = False

    def _body_values(self) -> tuple[Any, ...]:
        return (
            _side_code(self.side),
            int(self.walking),
            self.phase_pct,
            self.knee_angle_rad,
            self.knee_velocity_rad_s,
            self.thigh_angle_rad,
            self.sim_time_s,
            self.stride_index,
            int(self.heel_strike),
        )

    @classmethod
    def _from_body(cls, v: tuple[Any, ...], header: dict[str, int]) -> GaitTruth:
        return cls(
            side=_side_name(v[0]),
            walking=bool(v[1]),
            phase_pct=v[2],
            knee_angle_rad=v[3],
            knee_velocity_rad_s=v[4],
            thigh_angle_rad=v[5],
            sim_time_s=v[6],
            stride_index=v[7],
            heel_strike=bool(v[8]),
            **header,
        )

    def validate(self) -> None:
        for name in ("knee_angle_rad", "knee_velocity_rad_s", "thigh_angle_rad", "sim_time_s"):
            _require_finite(name, getattr(self, name))
        if self.walking and not 0.0 <= self.phase_pct < 100.0:
            raise DecodeError(f"walking truth with phase {self.phase_pct} outside [0, 100)")


@dataclass(frozen=True, slots=True)
class TorqueRef(Message):
    """Reference torque τ_r = A·M_bio(φ)·fade for one leg, as computed by the torque service."""

    SCHEMA_ID: ClassVar[int] = 4
    _BODY: ClassVar[struct.Struct] = struct.Struct("<BBfffd")

    side: str = "right"
    assist_state: AssistState = AssistState.STANDBY
    ref_nm: float = 0.0
    assist_scale: float = 0.0
    phase_pct: float = 0.0
    sim_time_s: float = 0.0

    def _body_values(self) -> tuple[Any, ...]:
        return (
            _side_code(self.side),
            int(self.assist_state),
            self.ref_nm,
            self.assist_scale,
            self.phase_pct,
            self.sim_time_s,
        )

    @classmethod
    def _from_body(cls, v: tuple[Any, ...], header: dict[str, int]) -> TorqueRef:
        return cls(
            side=_side_name(v[0]),
            assist_state=AssistState(v[1]),
            ref_nm=v[2],
            assist_scale=v[3],
            phase_pct=v[4],
            sim_time_s=v[5],
            **header,
        )

    def validate(self) -> None:
        _require_finite("ref_nm", self.ref_nm)
        _require_finite("assist_scale", self.assist_scale)


@dataclass(frozen=True, slots=True)
class TorqueMeasured(Message):
    """What the actuator reported for one control tick, with the command that was sent."""

    SCHEMA_ID: ClassVar[int] = 5
    _BODY: ClassVar[struct.Struct] = struct.Struct("<BBBBfffffff")

    side: str = "right"
    motor_id: int = 1
    error_code: int = 0
    assist_state: AssistState = AssistState.STANDBY
    measured_nm: float = 0.0
    command_nm: float = 0.0
    ref_nm: float = 0.0
    motor_position_rad: float = 0.0
    motor_velocity_rad_s: float = 0.0
    motor_torque_nm: float = 0.0
    temperature_c: float = 0.0

    def _body_values(self) -> tuple[Any, ...]:
        return (
            _side_code(self.side),
            self.motor_id,
            self.error_code,
            int(self.assist_state),
            self.measured_nm,
            self.command_nm,
            self.ref_nm,
            self.motor_position_rad,
            self.motor_velocity_rad_s,
            self.motor_torque_nm,
            self.temperature_c,
        )

    @classmethod
    def _from_body(cls, v: tuple[Any, ...], header: dict[str, int]) -> TorqueMeasured:
        return cls(
            side=_side_name(v[0]),
            motor_id=v[1],
            error_code=v[2],
            assist_state=AssistState(v[3]),
            measured_nm=v[4],
            command_nm=v[5],
            ref_nm=v[6],
            motor_position_rad=v[7],
            motor_velocity_rad_s=v[8],
            motor_torque_nm=v[9],
            temperature_c=v[10],
            **header,
        )

    def validate(self) -> None:
        _require_finite("command_nm", self.command_nm)


class TorqueInputs:
    """Bits of ``TorqueState.inputs``: which measurements the tick had."""

    REPLY = 1  # a motor reply (position, velocity, motor torque, temperature, error)
    SENSOR = 2  # a torque-sensor reading (measured_nm)
    # Version 2: the tick had it, but it is older than the reply timeout
    # (torque.can_reply_timeout_s), so the controller no longer acts on it.
    REPLY_STALE = 4
    SENSOR_STALE = 8
    ALL = REPLY | SENSOR | REPLY_STALE | SENSOR_STALE


@dataclass(frozen=True, slots=True)
class TorqueState(Message):
    """One control tick of one leg: the reference, the command sent and what was measured.

    Replaces the pair TorqueRef + TorqueMeasured (one message per leg per tick, not two).
    ``stamp_ns`` is the send time of the tick's CAN command and ``origin_ns`` that of the
    IMU frame behind the phase it used, so ``stamp_ns - origin_ns`` of the first state
    after each new estimate is the report's IMU→CAN latency. A measurement the tick did
    not have is 0.0 with its bit clear in ``inputs``; one it had but too old to act on
    has its stale bit set (:class:`TorqueInputs`).
    """

    SCHEMA_ID: ClassVar[int] = 7
    # 2: the stale bits of ``inputs``; a version-1 state never sets them.
    VERSION: ClassVar[int] = 2
    READS_VERSIONS: ClassVar[tuple[int, ...]] = (1,)
    _BODY: ClassVar[struct.Struct] = struct.Struct("<BBBBBdfffffffff")

    side: str = "right"
    motor_id: int = 1
    assist_state: AssistState = AssistState.STANDBY
    error_code: int = 0
    inputs: int = 0
    sim_time_s: float = 0.0
    ref_nm: float = 0.0
    assist_scale: float = 0.0
    phase_pct: float = 0.0
    command_nm: float = 0.0
    measured_nm: float = 0.0
    motor_position_rad: float = 0.0
    motor_velocity_rad_s: float = 0.0
    motor_torque_nm: float = 0.0
    temperature_c: float = 0.0

    def _body_values(self) -> tuple[Any, ...]:
        return (
            _side_code(self.side),
            self.motor_id,
            int(self.assist_state),
            self.error_code,
            self.inputs,
            self.sim_time_s,
            self.ref_nm,
            self.assist_scale,
            self.phase_pct,
            self.command_nm,
            self.measured_nm,
            self.motor_position_rad,
            self.motor_velocity_rad_s,
            self.motor_torque_nm,
            self.temperature_c,
        )

    @classmethod
    def _from_body(cls, v: tuple[Any, ...], header: dict[str, int]) -> TorqueState:
        return cls(
            side=_side_name(v[0]),
            motor_id=v[1],
            assist_state=AssistState(v[2]),
            error_code=v[3],
            inputs=v[4],
            sim_time_s=v[5],
            ref_nm=v[6],
            assist_scale=v[7],
            phase_pct=v[8],
            command_nm=v[9],
            measured_nm=v[10],
            motor_position_rad=v[11],
            motor_velocity_rad_s=v[12],
            motor_torque_nm=v[13],
            temperature_c=v[14],
            **header,
        )

    def validate(self) -> None:
        for name in ("command_nm", "ref_nm", "assist_scale", "sim_time_s"):
            _require_finite(name, getattr(self, name))
        if self.inputs & ~TorqueInputs.ALL:
            raise DecodeError(f"inputs {self.inputs:#x} has unknown bits")
        stale_without_value = (
            self.inputs & TorqueInputs.REPLY_STALE and not self.inputs & TorqueInputs.REPLY
        ) or (self.inputs & TorqueInputs.SENSOR_STALE and not self.inputs & TorqueInputs.SENSOR)
        if stale_without_value:
            raise DecodeError(f"inputs {self.inputs:#x}: stale, yet missing")
        if self.side == "center":
            raise DecodeError("torque states are per leg")

    def as_ref(self) -> TorqueRef:
        """The TorqueRef view (what recordings made before TorqueState carried)."""
        return TorqueRef(
            side=self.side,
            assist_state=self.assist_state,
            ref_nm=self.ref_nm,
            assist_scale=self.assist_scale,
            phase_pct=self.phase_pct,
            sim_time_s=self.sim_time_s,
            seq=self.seq,
            stamp_ns=self.stamp_ns,
            origin_ns=self.origin_ns,
        )

    def as_measured(self) -> TorqueMeasured:
        """The TorqueMeasured view (what recordings made before TorqueState carried)."""
        return TorqueMeasured(
            side=self.side,
            motor_id=self.motor_id,
            error_code=self.error_code,
            assist_state=self.assist_state,
            measured_nm=self.measured_nm,
            command_nm=self.command_nm,
            ref_nm=self.ref_nm,
            motor_position_rad=self.motor_position_rad,
            motor_velocity_rad_s=self.motor_velocity_rad_s,
            motor_torque_nm=self.motor_torque_nm,
            temperature_c=self.temperature_c,
            seq=self.seq,
            stamp_ns=self.stamp_ns,
            origin_ns=self.origin_ns,
        )


MESSAGE_TYPES: dict[int, type[Message]] = {
    cls.SCHEMA_ID: cls
    for cls in (
        ImuSample,
        PhaseEstimate,
        GaitTruth,
        TorqueRef,
        TorqueMeasured,
        ImuFrame,
        TorqueState,
    )
}


def decode_any(payload: bytes) -> Message:
    """Decode a payload whose type is only known from its header (not a batch)."""
    if len(payload) < HEADER_SIZE:
        raise DecodeError(f"payload of {len(payload)} bytes is shorter than the header")
    (schema_id,) = _SCHEMA_ID.unpack_from(payload)
    try:
        cls = MESSAGE_TYPES[schema_id]
    except KeyError:
        if schema_id == BATCH_SCHEMA_ID:
            raise DecodeError("a batch holds several messages: use decode_all") from None
        raise DecodeError(f"unknown schema id {schema_id}") from None
    return cls.decode(payload)


# --- batches: several messages of one publisher in one payload ----------------
#
# Observer-only streams (torque telemetry, simulation truth) leave a few ticks at a time;
# a put costs its publisher and every reader a wake-up, which on a small board is most
# of a message's price (docs/performance.md). A batch is a container, not a message of
# its own: each item is a complete encoded message with its own sequence number and
# stamps, so readers see exactly the messages a publisher made one by one, and the
# recorder stores the items, not the batch (recordings do not change).
#
#     header (schema 8, seq = first item's, stamp = send time) | uint16 item_schema_id |
#     uint16 count | count x item payload (fixed size, header included)

BATCH_SCHEMA_ID = 8
BATCH_VERSION = 1
MAX_BATCH_ITEMS = 1024
_SCHEMA_ID = struct.Struct("<H")
_BATCH_INFO = struct.Struct("<HH")
_BATCH_PREFIX = HEADER_SIZE + _BATCH_INFO.size


def encode_batch(items: list[bytes], stamp_ns: int) -> bytes:
    """One payload holding ``items``: encoded messages of one type, in publish order."""
    if not 1 <= len(items) <= MAX_BATCH_ITEMS:
        raise ValueError(f"a batch holds 1-{MAX_BATCH_ITEMS} messages, got {len(items)}")
    schema_id, _, _, first_seq = HEADER.unpack_from(items[0])[:4]
    return b"".join(
        (
            HEADER.pack(BATCH_SCHEMA_ID, BATCH_VERSION, 0, first_seq, stamp_ns, 0),
            _BATCH_INFO.pack(schema_id, len(items)),
            *items,
        )
    )


def is_batch(payload: bytes) -> bool:
    return len(payload) >= 2 and _SCHEMA_ID.unpack_from(payload)[0] == BATCH_SCHEMA_ID


def split_batch(payload: bytes) -> list[bytes]:
    """The item payloads of a batch, their framing checked (their bodies are not)."""
    if len(payload) < _BATCH_PREFIX:
        raise DecodeError(f"batch of {len(payload)} bytes is shorter than its prefix")
    schema_id, version = HEADER.unpack_from(payload)[:2]
    if schema_id != BATCH_SCHEMA_ID:
        raise DecodeError(f"schema id {schema_id} is not a batch")
    if version != BATCH_VERSION:
        raise DecodeError(f"unsupported batch version {version}")
    item_schema, count = _BATCH_INFO.unpack_from(payload, HEADER_SIZE)
    cls = MESSAGE_TYPES.get(item_schema)
    if cls is None:
        raise DecodeError(f"batch of unknown schema id {item_schema}")
    if not 1 <= count <= MAX_BATCH_ITEMS:
        raise DecodeError(f"batch count {count} outside 1-{MAX_BATCH_ITEMS}")
    size = HEADER_SIZE + cls._BODY.size
    if len(payload) != _BATCH_PREFIX + count * size:
        raise DecodeError(
            f"batch of {count} {cls.__name__} is {len(payload)} bytes, "
            f"expected {_BATCH_PREFIX + count * size}"
        )
    items = [payload[k : k + size] for k in range(_BATCH_PREFIX, len(payload), size)]
    for item in items:
        if _SCHEMA_ID.unpack_from(item)[0] != item_schema:
            raise DecodeError(f"batch of {cls.__name__} holds another schema")
    return items


def decode_all(payload: bytes, msg_type: type[M] | None = None) -> list[M]:
    """The messages of a payload: one, or every item of a batch (all valid, or DecodeError).

    ``msg_type`` is the type the key carries; None takes the type from the header.
    """
    if not is_batch(payload):
        return [msg_type.decode(payload) if msg_type else decode_any(payload)]  # type: ignore[list-item]
    items = split_batch(payload)
    decode = (msg_type or MESSAGE_TYPES[_BATCH_INFO.unpack_from(payload, HEADER_SIZE)[0]]).decode
    return [decode(item) for item in items]  # type: ignore[misc]


# --- status: low rate, so JSON for readability --------------------------------

STATUS_SCHEMA = "exo.status"
STATUS_VERSION = 1


@dataclass(frozen=True, slots=True)
class StatusReport:
    """Periodic service health on ``exo/{device}/status/{service}`` (JSON, schema
    ``exo.status`` v1)."""

    service: str
    state: str
    seq: int
    stamp_ns: int
    counters: dict[str, Any] = field(default_factory=dict)
    # Events since the last report, e.g. safety transitions ({t_s, from_state, to_state,
    # reason, ...}); a report carrying events is sent at once, not at the next period.
    events: list[dict[str, Any]] = field(default_factory=list)

    def encode(self) -> bytes:
        return json.dumps(
            {"schema": STATUS_SCHEMA, "version": STATUS_VERSION, **asdict(self)}
        ).encode()

    @classmethod
    def decode(cls, payload: bytes) -> StatusReport:
        try:
            tree = json.loads(payload)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DecodeError(f"status payload is not JSON: {exc}") from exc
        if not isinstance(tree, dict) or tree.get("schema") != STATUS_SCHEMA:
            raise DecodeError("status payload has the wrong schema")
        if tree.get("version") != STATUS_VERSION:
            raise DecodeError(f"unsupported status version {tree.get('version')}")
        try:
            return cls(
                service=str(tree["service"]),
                state=str(tree["state"]),
                seq=int(tree["seq"]),
                stamp_ns=int(tree["stamp_ns"]),
                counters=dict(tree.get("counters", {})),
                events=[dict(e) for e in tree.get("events", [])],
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise DecodeError(f"status payload is incomplete: {exc}") from exc
