"""Live IMU drivers: a template-method base class, an ASCII line driver, and the source.

:class:`ImuDriver` is what a real IMU set implements. Its public :meth:`ImuDriver.read`
owns the timeout, validation, malformed-input accounting and the rotation into our sensor
frames (docs/frames.md); an implementation overrides only :meth:`ImuDriver._read_internal`
(and :meth:`ImuDriver._close_internal` if it owns a resource). The lifecycle is in the
base, as in python-can's ``BusABC``: ``close()`` is idempotent, the driver is a context
manager, and a driver garbage-collected while still open warns (``ResourceWarning``).

:class:`SerialLineImuDriver` reads one reading per line from any binary file-like object:
a pyserial ``serial.Serial`` (pyserial is optional and not a dependency), a FIFO, a file,
or ``io.BytesIO`` in tests. The line format (ASCII, LF or CRLF)::

    <t_s>,<side>,<segment>,<gx>,<gy>,<gz>,<ax>,<ay>,<az>[*HH]

- ``t_s``: device time in seconds (per sensor non-decreasing);
- ``side``/``segment``: ``left``/``right`` + ``thigh``/``shank``, or ``center`` + ``pelvis``;
- gyro in rad/s, accelerometer (specific force) in m/s², in the device's axes; the
  driver's ``rotations`` map them into our sensor frame (identity by default);
- ``*HH``: optional checksum, two hex digits, XOR of every byte before the ``*`` (as NMEA);
- empty lines and lines starting with ``#`` are ignored; ``nan`` marks a faulty channel.

:class:`LiveImuSource` groups readings into :class:`GaitSample` frames (all sensors with one
device time) for the bridge; it is self-paced (the hardware sets the rate) and has no
ground truth (``truth`` is empty, ``speed_mps`` NaN).
"""

from __future__ import annotations

import logging
import math
import os
import stat
import time
import warnings
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import BinaryIO, Final

from exolink.config import ExoConfig
from exolink.errors import ConfigError, DecodeError, ExoError, StaleDataError
from exolink.scenario import Scenario
from gaitsim.imu_synthesis import IDENTITY, SENSORS, Matrix3
from gaitsim.synthetic_source import GaitSample, SegmentImu, reject_gait_events

log = logging.getLogger("exo.imu_bridge.live")

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class ImuReading:
    """One sensor's reading: device time, which sensor, gyro (rad/s) and accel (m/s²)."""

    t_s: float
    side: str
    segment: str
    gyro: Vec3
    accel: Vec3


class _EndOfStream:
    __slots__ = ()

    def __repr__(self) -> str:
        return "END_OF_STREAM"


END_OF_STREAM: Final = _EndOfStream()


def _rotate(r: Matrix3, v: Vec3) -> Vec3:
    return (
        r[0][0] * v[0] + r[0][1] * v[1] + r[0][2] * v[2],
        r[1][0] * v[0] + r[1][1] * v[1] + r[1][2] * v[2],
        r[2][0] * v[0] + r[2][1] * v[1] + r[2][2] * v[2],
    )


class ImuDriver(ABC):
    """Base of every live IMU driver (template method: override ``_read_internal``)."""

    def __init__(
        self,
        *,
        timeout_s: float = 1.0,
        rotations: Mapping[tuple[str, str], Matrix3] | None = None,
        skip_malformed: bool = True,
    ) -> None:
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ConfigError(f"timeout_s must be finite and > 0, got {timeout_s}")
        rotations = dict(rotations or {})
        for key in rotations:
            if key not in SENSORS:
                raise ConfigError(f"rotation for unknown sensor {key}; sensors are {SENSORS}")
        self.timeout_s = timeout_s
        self.rotations = rotations
        self.skip_malformed = skip_malformed
        self.malformed = 0  # lines/packets dropped as malformed (only when skip_malformed)
        self._last_t: dict[tuple[str, str], float] = {}
        self._closed = False

    # --- the public API (owned here) ----------------------------------------------------
    def read(self, timeout_s: float | None = None) -> ImuReading | None:
        """The next valid reading in our sensor frame, or None at the end of the stream.

        Raises :class:`StaleDataError` when nothing valid arrives within the timeout, and
        :class:`DecodeError` for malformed input unless ``skip_malformed`` (then counted in
        ``malformed``). Device time must not go backwards per sensor.
        """
        if self._closed:
            raise ExoError(f"{type(self).__name__} is closed")
        timeout = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        while True:
            remaining = max(deadline - time.monotonic(), 0.0)
            try:
                raw = self._read_internal(remaining)
                if raw is END_OF_STREAM:
                    return None
                if raw is not None:
                    return self._validated(raw)  # type: ignore[arg-type]
            except DecodeError:
                if not self.skip_malformed:
                    raise
                self.malformed += 1
                if self.malformed in (1, 10, 100) or self.malformed % 1000 == 0:
                    log.warning(
                        "%s: %d malformed IMU readings so far",
                        type(self).__name__,
                        self.malformed,
                        exc_info=self.malformed == 1,
                    )
            if time.monotonic() >= deadline:
                raise StaleDataError(f"no valid IMU reading within {timeout:.3f} s")

    def _validated(self, raw: ImuReading) -> ImuReading:
        key = (raw.side, raw.segment)
        if key not in SENSORS:
            raise DecodeError(f"unknown sensor {raw.side}/{raw.segment}")
        if not math.isfinite(raw.t_s):
            raise DecodeError(f"non-finite device time {raw.t_s!r}")
        if len(raw.gyro) != 3 or len(raw.accel) != 3:
            raise DecodeError("gyro and accel need three channels each")
        last = self._last_t.get(key)
        if last is not None and raw.t_s < last:
            raise DecodeError(
                f"device time of {raw.side}/{raw.segment} went backwards ({raw.t_s} < {last})"
            )
        self._last_t[key] = raw.t_s
        rotation = self.rotations.get(key, IDENTITY)
        if rotation is IDENTITY:
            return raw
        return ImuReading(
            raw.t_s,
            raw.side,
            raw.segment,
            _rotate(rotation, raw.gyro),
            _rotate(rotation, raw.accel),
        )

    # --- hooks ----------------------------------------------------------------------------
    @abstractmethod
    def _read_internal(self, timeout_s: float) -> ImuReading | _EndOfStream | None:
        """Wait at most ``timeout_s`` for one raw reading (device axes).

        Return the reading, None if nothing arrived in time, or ``END_OF_STREAM``; raise
        :class:`DecodeError` for malformed input.
        """

    def _close_internal(self) -> None:  # noqa: B027 - optional hook, nothing to close by default
        """Release the driver's resources (called once)."""

    # --- lifecycle ------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._close_internal()

    def __enter__(self) -> ImuDriver:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:
        if not getattr(self, "_closed", True):
            warnings.warn(f"{type(self).__name__} was not closed", ResourceWarning, stacklevel=2)
            self.close()


def checksum(payload: bytes) -> int:
    """XOR of all bytes (the ``*HH`` suffix of the line format)."""
    value = 0
    for b in payload:
        value ^= b
    return value


def format_line(reading: ImuReading, *, with_checksum: bool = True) -> bytes:
    """One reading in the line format (the inverse of parsing; for tests and simulators)."""
    fields = [
        repr(float(reading.t_s)),
        reading.side,
        reading.segment,
        *(repr(float(v)) for v in reading.gyro + reading.accel),
    ]
    payload = ",".join(fields).encode("ascii")
    if with_checksum:
        payload += b"*%02X" % checksum(payload)
    return payload + b"\n"


def parse_line(line: bytes) -> ImuReading | None:
    """A reading from one line (None for blank and comment lines); DecodeError if malformed."""
    text = line.strip()
    if not text or text.startswith(b"#"):
        return None
    payload, star, check = text.partition(b"*")
    if star:
        try:
            expected = int(check, 16)
        except ValueError as exc:
            raise DecodeError(f"bad checksum field {check!r}") from exc
        if len(check) != 2 or checksum(payload) != expected:
            raise DecodeError(f"checksum mismatch in {text!r}")
    try:
        parts = payload.decode("ascii").split(",")
    except UnicodeDecodeError as exc:
        raise DecodeError(f"non-ASCII IMU line {text!r}") from exc
    if len(parts) != 9:
        raise DecodeError(f"IMU line needs 9 fields, got {len(parts)}: {text!r}")
    try:
        values = [float(p) for p in (parts[0], *parts[3:])]
    except ValueError as exc:
        raise DecodeError(f"non-numeric field in {text!r}") from exc
    if any(math.isinf(v) for v in values):
        raise DecodeError(f"infinite value in {text!r}")
    return ImuReading(
        values[0],
        parts[1].strip(),
        parts[2].strip(),
        (values[1], values[2], values[3]),
        (values[4], values[5], values[6]),
    )


class SerialLineImuDriver(ImuDriver):
    """The ASCII line format over any binary stream with ``readline()``.

    ``eof_on_empty``: an empty read means end of stream (files, BytesIO, FIFOs whose writer
    closed). For a serial port an empty read is a timeout, so pass False. If the stream has
    a ``timeout`` attribute (pyserial), it is set to the remaining time before each read.
    ``owns_stream``: close the stream with the driver.
    """

    MAX_LINE = 512  # longer lines are garbage (noise on the wire), not readings

    def __init__(
        self,
        stream: BinaryIO,
        *,
        eof_on_empty: bool = True,
        owns_stream: bool = True,
        **kwargs: object,
    ) -> None:
        super().__init__(**kwargs)  # type: ignore[arg-type]
        self.stream = stream
        self.eof_on_empty = eof_on_empty
        self.owns_stream = owns_stream
        self._partial = b""

    def _read_internal(self, timeout_s: float) -> ImuReading | _EndOfStream | None:
        if hasattr(self.stream, "timeout"):
            self.stream.timeout = timeout_s  # type: ignore[attr-defined]
        chunk = self.stream.readline(self.MAX_LINE + 1)
        if not chunk:
            if self.eof_on_empty:
                if self._partial:  # a last line without newline still counts
                    line, self._partial = self._partial, b""
                    return parse_line(line)
                return END_OF_STREAM
            return None
        line = self._partial + chunk
        if not line.endswith(b"\n"):
            if len(line) > self.MAX_LINE:
                self._partial = b""
                raise DecodeError(f"IMU line longer than {self.MAX_LINE} bytes")
            self._partial = line  # a timeout in the middle of a line
            return None
        self._partial = b""
        return parse_line(line)

    def _close_internal(self) -> None:
        if self.owns_stream:
            self.stream.close()


def open_port(port: str, baudrate: int, timeout_s: float) -> SerialLineImuDriver:
    """A driver on a serial device (needs pyserial) or on a file/FIFO (plain ``open``)."""
    try:
        mode = os.stat(port).st_mode
    except OSError as exc:
        raise ConfigError(f"IMU port {port!r} cannot be opened: {exc}") from exc
    if stat.S_ISCHR(mode):
        try:
            import serial  # type: ignore[import-not-found]  # optional: pip install pyserial
        except ImportError as exc:
            raise ConfigError(f"{port} is a serial device; install pyserial to use it") from exc
        stream = serial.Serial(port, baudrate=baudrate, timeout=timeout_s)
        return SerialLineImuDriver(stream, eof_on_empty=False, timeout_s=timeout_s)
    return SerialLineImuDriver(
        open(port, "rb"),
        eof_on_empty=True,  # noqa: SIM115 - owned
        timeout_s=timeout_s,
    )


class LiveImuSource:
    """Frames of live readings as GaitSamples (see the module docstring).

    A frame is the set of readings with one device time. It is emitted as soon as every
    expected sensor has reported, or when a reading with a later time arrives (sensors that
    did not report are absent: the node publishes nothing for them, like a dropout).
    Readings older than the last emitted frame are dropped and counted in ``late``.
    ``t_s`` is device time minus the first frame's device time.
    """

    self_paced = True

    def __init__(
        self, driver: ImuDriver, rate_hz: float, expected: tuple[tuple[str, str], ...] = SENSORS
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ConfigError(f"rate_hz must be finite and > 0, got {rate_hz}")
        self.driver = driver
        self.rate_hz = float(rate_hz)
        self.expected = frozenset(expected)
        self.late = 0
        self._pending: ImuReading | None = None
        self._t0: float | None = None
        self._last_frame_t = -math.inf
        self._k = 0

    @classmethod
    def from_config(cls, config: ExoConfig, scenario: Scenario | None) -> LiveImuSource:
        bridge = config.imu_bridge
        reject_gait_events("live", scenario)
        if not bridge.live_port:
            raise ConfigError("imu_bridge.live_port is required for the 'live' IMU source")
        driver = open_port(bridge.live_port, bridge.live_baudrate, bridge.live_timeout_s)
        return cls(driver, bridge.rate_hz)

    def _next(self) -> ImuReading | None:
        while True:
            reading = self.driver.read()
            if reading is None or reading.t_s > self._last_frame_t:
                return reading
            self.late += 1

    def step(self) -> GaitSample | None:
        first = self._pending if self._pending is not None else self._next()
        self._pending = None
        if first is None:
            return None
        t = first.t_s
        frame = {(first.side, first.segment): SegmentImu(first.gyro, first.accel)}
        while not self.expected <= frame.keys():
            reading = self._next()
            if reading is None:
                break
            if reading.t_s < t:  # another sensor's older reading: its frame has gone
                self.late += 1
                continue
            if reading.t_s > t:
                self._pending = reading
                break
            frame[(reading.side, reading.segment)] = SegmentImu(reading.gyro, reading.accel)
        if self._t0 is None:
            self._t0 = t
        self._last_frame_t = t
        k = self._k
        self._k += 1
        return GaitSample(k, t - self._t0, frame, {}, math.nan)

    def close(self) -> None:
        self.driver.close()
