"""``exo fuzz``: every decoder and parser that takes outside bytes, fed hostile input.

Each target takes one input (bytes) and may fail only with the error its callers
catch and count (a ``DecodeError``, a ``CanProtocolError``, a ``ConfigError``...). Any
other exception is a crash; an input that takes longer than ``HANG_S`` is a hang. The
``controller`` target also checks the one property that matters most: whatever the
bus and the estimator say, the motor gets a non-zero command only in ASSIST, and never
beyond the torque and rate limits.

Inputs are random bytes half of the time and, the other half, mutations (bit flips,
overwritten, inserted and deleted bytes, cuts, splices) of valid inputs of the target
(structure-aware: a random byte string almost never gets past a length check). Seeded,
so a run can be repeated exactly. The unit tests run the same targets
(tests/unit/test_fuzz_targets.py); anything found becomes a regression test there.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import random
import signal
import struct
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import can

from deploy.can_relay.core import (
    OP_BINARY,
    OP_TEXT,
    CanFrame,
    Phase,
    RelayCore,
    encode_can_binary,
    encode_ws_frame,
)
from exolink import keys
from exolink.can_codec import (
    ENTER_MOTOR_MODE,
    REPLY_ARBITRATION_ID,
    MitCommand,
    MitReply,
    MotorCommandFrame,
    RawFrame,
    TorqueSensorReading,
    classify_frame,
    encode_command,
    encode_reply,
    encode_torque_sensor,
    torque_sensor_arbitration_id,
)
from exolink.can_loopback import (
    CONTROL,
    HEADER,
    MAGIC,
    MalformedDatagram,
    decode_datagram,
    encode_frame,
)
from exolink.config import load_config
from exolink.errors import CanProtocolError, ConfigError, DecodeError
from exolink.firmware_variants import FIRMWARE_RANGES
from exolink.messages import (
    AssistState,
    GaitState,
    GaitTruth,
    ImuFrame,
    PhaseEstimate,
    StatusReport,
    TorqueState,
    decode_all,
    encode_batch,
)
from exolink.scenario import load_scenario
from services.torque.controller import ControllerParams
from services.torque.core import TorqueCore

HANG_S = 2.0
MAX_RANDOM_BYTES = 300


class Hang(Exception):
    """An input took longer than ``HANG_S``."""


@dataclass(frozen=True)
class Target:
    name: str
    what: str
    run: Callable[[bytes], None]
    # The errors the target's callers catch: everything else is a crash.
    allowed: tuple[type[BaseException], ...]
    seeds: Callable[[], list[bytes]]


@dataclass
class TargetResult:
    name: str
    what: str
    cases: int = 0
    rejected: int = 0  # inputs refused with an allowed error (the normal outcome)
    crashes: int = 0
    hangs: int = 0
    slowest_ms: float = 0.0
    seconds: float = 0.0
    findings: list[dict[str, str]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.crashes == 0 and self.hangs == 0


# --- the targets ------------------------------------------------------------------------
_RANGES = list(FIRMWARE_RANGES.values())


def _split_id(data: bytes) -> tuple[int, bytes]:
    head = int.from_bytes(data[:2].ljust(2, b"\0"), "little")
    return head & 0x7FF, data[2:10]


def _mit_codec(data: bytes) -> None:
    arbitration_id, body = _split_id(data)
    for ranges in _RANGES:
        with contextlib.suppress(CanProtocolError):
            classify_frame(arbitration_id, body, ranges)
    # The same bytes as every frame kind the torque service decodes, whatever the id.
    for ranges in _RANGES:
        with contextlib.suppress(CanProtocolError):
            classify_frame(0x01, data[:8], ranges)


def _mit_seeds() -> list[bytes]:
    ranges = _RANGES[0]
    frames = [
        encode_command(MitCommand(0.1, 0.2, 5.0, 1.0, 3.0), ranges),
        encode_reply(MitReply(1, 0.5, -1.0, 2.0, 31, 0), ranges),
        encode_reply(MitReply(2, 0.5, -1.0, 2.0, None, None), ranges),
        encode_torque_sensor(TorqueSensorReading(0x11, 4.5)),
        ENTER_MOTOR_MODE,
    ]
    return [(k + 1).to_bytes(2, "little") + f for k, f in enumerate(frames)]


def _messages(data: bytes) -> None:
    decode_all(data)


def _message_seeds() -> list[bytes]:
    items = [TorqueState(side="left", ref_nm=2.0).encode_with(k, 10 + k, 5) for k in range(1, 4)]
    return [
        ImuFrame(sim_time_s=1.0, present=31).encode_with(1, 2, 3),
        PhaseEstimate(phase_pct=42.0).encode_with(4, 5, 6),
        GaitTruth(side="left", phase_pct=3.0).encode_with(7, 8, 9),
        items[0],
        encode_batch(items, 99),
    ]


def _status(data: bytes) -> None:
    StatusReport.decode(data)


def _status_seeds() -> list[bytes]:
    return [
        StatusReport(
            "torque", "ASSIST/ASSIST", 3, 4, {"ticks": 5}, [{"kind": "safety", "t_s": 1.0}]
        ).encode()
    ]


def _loopback(data: bytes) -> None:
    decode_datagram(data, "exo")


def _loopback_seeds() -> list[bytes]:
    frame = encode_frame(
        can.Message(arbitration_id=0x01, data=bytes(range(8)), is_extended_id=False), 1, 1.5
    )
    fd = encode_frame(
        can.Message(arbitration_id=0x1ABCDE, data=bytes(12), is_fd=True, is_extended_id=True),
        2,
        1.5,
    )
    hello = HEADER.pack(MAGIC, 0, 1.0, 0, CONTROL, 0)
    return [frame, frame * 3, fd, hello]


def _relay(data: bytes) -> None:
    """The bus server's HTTP, WebSocket, JSON and binary paths: one client sends
    ``data`` (raw, then as each kind of WebSocket message); another must still get
    frames, and no input may reach the relay's internal-error path."""
    core = RelayCore("exo", clock=lambda: 0.0, max_pending=1 << 16)
    fresh = core.connect()
    core.receive(fresh, data)
    opened = _open_relay_client(core)
    for opcode in (OP_TEXT, OP_BINARY, 0x9, 0xA, 0x8, 0x3):
        if core.clients[opened].phase is Phase.CLOSED:
            break
        core.receive(opened, encode_ws_frame(opcode, data, b"\x11\x22\x33\x44"))
    if core.client_errors:
        raise AssertionError(f"{core.client_errors} clients hit the relay's internal-error path")
    a, b = _open_relay_client(core), _open_relay_client(core)
    core.receive(
        a,
        encode_ws_frame(
            OP_BINARY, encode_can_binary(CanFrame(0.0, 0x01, 8, 0, bytes(8))), b"\x11\x22\x33\x44"
        ),
    )
    if not core.take_output(b):
        raise AssertionError("the bus stopped relaying after this input")


_UPGRADE = (
    b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
    b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
    b"Sec-WebSocket-Protocol: can.binary+json.v1\r\n\r\n"
)


def _open_relay_client(core: RelayCore) -> int:
    cid = core.connect()
    core.receive(cid, _UPGRADE)
    core.receive(
        cid,
        encode_ws_frame(OP_TEXT, b'{"type": "bus_request", "payload": {}}', b"\x11\x22\x33\x44"),
    )
    core.sent(cid, len(core.take_output(cid)))
    return cid


def _relay_seeds() -> list[bytes]:
    return [
        _UPGRADE,
        b'{"type": "message", "payload": {"arbitration_id": 1, "data": [1, 2]}}',
        b'{"type": "bus_request", "payload": {"config": {"receive_own_messages": true}}}',
        encode_can_binary(CanFrame(1.0, 0x01, 8, 0, bytes(8))),
    ]


def _torque_control(data: bytes) -> None:
    core = TorqueCore(ControllerParams(), {"right": 1, "left": 2}, -1, _RANGES[0])
    ok, payload = core.control(data.decode("utf-8", "replace"), 1.0)
    tree = json.loads(payload)
    if not isinstance(tree, dict) or ok == ("error" in tree):
        raise AssertionError(f"control answer {payload!r} does not say what happened")


def _torque_control_seeds() -> list[bytes]:
    return [
        b"action=enable",
        b"action=disable&side=left",
        b"action=reset&side=right",
        b"action=status",
        b"action=enable&side=left&side=right",
    ]


def _from_file(data: bytes, name: str, load: Callable[[Path], object]) -> None:
    """Loaders take paths: the input goes through a file, as a user's would."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / name
        path.write_bytes(data)
        load(path)


def _config(data: bytes) -> None:
    _from_file(data, "exo.yaml", load_config)


def _config_seeds() -> list[bytes]:
    return [
        b"torque:\n  sides: [left, right]\n  kp: 0.8\n  phase_timeout_s: 0.03\n",
        b"zenoh:\n  listen: [tcp/127.0.0.1:7447]\ncan:\n  interface: exo-loopback\n",
        b"motor_emul:\n  faults:\n    - {kind: drop, at_s: 1.0, duration_s: 0.5}\n",
    ]


def _scenario(data: bytes) -> None:
    _from_file(data, "scenario.yaml", load_scenario)


def _scenario_seeds() -> list[bytes]:
    return [
        b"name: s\nduration_s: 10\ngait: {speed_mps: 1.0}\nevents:\n"
        b"  - {t: 2.0, action: stop, duration_s: 1.0}\n"
        b"  - {t: 5.0, action: kill, service: phase}\n"
    ]


def _mcap(data: bytes) -> None:
    """``exo check`` and ``exo recover`` on a damaged recording: a verdict, never a crash."""
    from deploy.recording.recovery import recover
    from deploy.recording.validate import validate

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "in.mcap"
        path.write_bytes(data)
        result = validate(path)
        if not isinstance(result, dict) or "ok" not in result:
            raise AssertionError("exo check gave no verdict")
        with contextlib.suppress(OSError, ValueError):
            recover(path, Path(tmp) / "out.mcap")


_MCAP_SEED: list[bytes] = []


def _mcap_seeds() -> list[bytes]:
    if not _MCAP_SEED:
        from mcap.writer import Writer

        from deploy.recording.core import RecordingCore

        class _Sink:
            def __init__(self, writer: Writer) -> None:
                self._writer = writer

            def register_schema(self, name: str, encoding: str, data: bytes) -> int:
                return self._writer.register_schema(name, encoding, data)

            def register_channel(
                self,
                topic: str,
                message_encoding: str,
                schema_id: int,
                metadata: dict[str, str] | None = None,
            ) -> int:
                return self._writer.register_channel(
                    topic, message_encoding, schema_id, metadata or {}
                )

            def add_message(
                self,
                channel_id: int,
                log_time: int,
                data: bytes,
                publish_time: int,
                sequence: int = 0,
            ) -> None:
                self._writer.add_message(channel_id, log_time, data, publish_time, sequence)

        stream = io.BytesIO()
        writer = Writer(stream)
        writer.start()
        core = RecordingCore(_Sink(writer))
        for k, payload in enumerate(_message_seeds()):
            core.on_payload(f"exo/{keys.DEFAULT_DEVICE}/test/{k}", payload, 1_000 + k)
        core.on_payload(keys.for_device().status("torque"), _status_seeds()[0], 2_000)
        writer.finish()
        _MCAP_SEED.append(stream.getvalue())
    return list(_MCAP_SEED)


def _controller(data: bytes) -> None:
    """Bytes drive the torque service's core tick by tick, as its bus and phase feed
    would: driver replies, torque-sensor frames, frames on any id with any flags, and
    phase estimates, all from the input. What it puts on the bus is decoded: only in
    ASSIST may a command carry torque, never beyond the limits, never faster than the
    rate limit."""
    params = ControllerParams()
    ranges = _RANGES[0]
    core = TorqueCore(params, {"right": 1}, 1, ranges)
    core.enable(0.0)
    now, previous = 0.0, 0.0
    for k in range(0, len(data) - 11, 12):
        chunk = data[k : k + 12]
        dt = 0.001 * (1 + chunk[0] % 4)
        now += dt
        flags = chunk[1]
        frames: list[RawFrame] = []
        if flags & 1:
            frames.append((REPLY_ARBITRATION_ID, 0, chunk[4:12], now))
        if flags & 4:
            # Any torque of ±32 N·m, or, with bit 1, the raw bytes of a broken frame.
            torque_nm = struct.unpack_from("<h", chunk, 2)[0] / 1000
            sensor = (
                chunk[4:12]
                if flags & 2
                else encode_torque_sensor(TorqueSensorReading(1, torque_nm))
            )
            frames.append((torque_sensor_arbitration_id(1), 0, sensor, now))
        if flags & 32:
            # Any id, any flags, any length: foreign, malformed or unknown frames.
            arbitration_id = chunk[2] | (chunk[3] & 0x07) << 8
            frames.append((arbitration_id, chunk[3] >> 3 & 0x07, chunk[4 : 4 + chunk[0] % 9], now))
        core.receive(now, frames)
        phase = None
        if flags & 8:
            with contextlib.suppress(DecodeError):
                phase = PhaseEstimate(
                    phase_pct=chunk[2] * 100.0 / 256,
                    confidence=chunk[3] / 255,
                    state=GaitState(chunk[4] % 3),
                )
                phase.validate()
        sent = core.step(
            now,
            dt,
            {"right": (phase, now) if phase is not None else None},
            phase_source_alive=bool(flags & 16),
        )
        (state,) = core.states
        command = 0.0
        for _, frame in sent:
            decoded = classify_frame(1, frame, ranges)
            if isinstance(decoded, MotorCommandFrame):
                command = decoded.command.t_ff
        core.sent(0)
        # The wire's 12-bit torque field truncates toward its minimum: what the firmware
        # reads is the command to within one step of it (a negative one up to a step
        # larger), and zero is a step's fraction away from 0.0.
        step = (ranges.t_max - ranges.t_min) / 4095
        if not math.isfinite(command) or abs(command) > params.max_torque_nm + step:
            raise AssertionError(f"command {command} beyond ±{params.max_torque_nm} N·m")
        if abs(command) > step and state != AssistState.ASSIST:
            raise AssertionError(f"command {command} N·m in {state.name}")
        # Dropping to zero is immediate by design (stale phase, faults); rising is not.
        if (
            abs(command) > step
            and abs(command - previous) > params.max_rate_nm_per_s * dt + 2 * step
        ):
            raise AssertionError(
                f"torque step {command - previous:+.3f} N·m in {dt * 1e3:.0f}"
                " ms, beyond the rate limit"
            )
        previous = command


def _controller_seeds() -> list[bytes]:
    reply = encode_reply(MitReply(1, 0.3, 0.5, 1.0, 30, 0), _RANGES[0])
    # Flags 29: a reply, a sensor reading, a walking phase estimate, a live source.
    walking = bytes((0, 29, 50, 250, 0, 0, 0, 0, 0, 0, 0, 0))
    healthy = bytes((0, 29, 50, 250)) + reply
    return [healthy * 200, (healthy * 50 + walking * 10) * 3]


TARGETS: dict[str, Target] = {
    t.name: t
    for t in (
        Target(
            "mit_codec",
            "MIT-mode CAN codec (classify_frame: any id, dlc 0-8)",
            _mit_codec,
            (CanProtocolError,),
            _mit_seeds,
        ),
        Target(
            "messages",
            "Zenoh message decoders and batches (decode_all)",
            _messages,
            (DecodeError,),
            _message_seeds,
        ),
        Target(
            "status", "status JSON (StatusReport.decode)", _status, (DecodeError,), _status_seeds
        ),
        Target(
            "can_loopback",
            "exo-loopback datagrams",
            _loopback,
            (MalformedDatagram,),
            _loopback_seeds,
        ),
        Target(
            "can_relay",
            "bus server: HTTP, WebSocket, JSON and binary paths",
            _relay,
            (),
            _relay_seeds,
        ),
        Target(
            "torque_control",
            "exo/{device}/torque/control query parameters",
            _torque_control,
            (),
            _torque_control_seeds,
        ),
        Target("config", "config files (YAML/JSON)", _config, (ConfigError,), _config_seeds),
        Target("scenario", "scenario files", _scenario, (ConfigError,), _scenario_seeds),
        Target("mcap", "recordings given to exo check / exo recover", _mcap, (), _mcap_seeds),
        Target(
            "controller",
            "torque controller fed arbitrary bus and phase input",
            _controller,
            (),
            _controller_seeds,
        ),
    )
}


# --- the engine -------------------------------------------------------------------------
def mutate(rng: random.Random, seed: bytes, others: list[bytes]) -> bytes:
    data = bytearray(seed)
    for _ in range(rng.randint(1, 6)):
        choice = rng.random()
        if choice < 0.25 and data:
            i = rng.randrange(len(data))
            data[i] ^= 1 << rng.randrange(8)
        elif choice < 0.45 and data:
            i = rng.randrange(len(data))
            data[i] = rng.choice((0, 0xFF, 0x7F, 0x80, rng.randrange(256)))
        elif choice < 0.6:
            i = rng.randrange(len(data) + 1)
            data[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        elif choice < 0.75 and data:
            i = rng.randrange(len(data))
            del data[i : i + rng.randint(1, 8)]
        elif choice < 0.85 and data:
            data = data[: rng.randrange(len(data) + 1)]
        elif others:
            other = rng.choice(others)
            cut = rng.randrange(len(other) + 1)
            data = data[: rng.randrange(len(data) + 1)] + bytearray(other[cut:])
    return bytes(data)


def inputs(target: Target, cases: int, seed: int) -> Iterator[bytes]:
    rng = random.Random(f"{seed}:{target.name}")
    seeds = target.seeds()
    yield from seeds
    for _ in range(max(0, cases - len(seeds))):
        if rng.random() < 0.5 or not seeds:
            yield bytes(rng.randrange(256) for _ in range(rng.randint(0, MAX_RANDOM_BYTES)))
        else:
            yield mutate(rng, rng.choice(seeds), seeds)


def run_target(
    target: Target, cases: int, seed: int = 0, progress: Callable[[int], None] | None = None
) -> TargetResult:
    result = TargetResult(target.name, target.what)
    started = time.perf_counter()
    previous = _arm_hang_alarm()
    try:
        for data in inputs(target, cases, seed):
            result.cases += 1
            case_started = time.perf_counter()
            try:
                if previous is not None:
                    signal.setitimer(signal.ITIMER_REAL, HANG_S)
                target.run(data)
            except Hang:
                result.hangs += 1
                _finding(result, data, "hang", f"over {HANG_S} s")
            except target.allowed:
                result.rejected += 1
            except Exception as exc:
                result.crashes += 1
                _finding(result, data, type(exc).__name__, str(exc))
            finally:
                if previous is not None:
                    signal.setitimer(signal.ITIMER_REAL, 0)
            result.slowest_ms = max(result.slowest_ms, (time.perf_counter() - case_started) * 1e3)
            if progress is not None:
                progress(1)
    finally:
        if previous is not None:
            signal.signal(signal.SIGALRM, previous)
    result.seconds = time.perf_counter() - started
    return result


def _arm_hang_alarm() -> Any:
    """SIGALRM interrupts a hanging case (main thread only; elsewhere hangs go unseen)."""

    def on_alarm(_signum: int, _frame: FrameType | None) -> None:
        raise Hang

    try:
        return signal.signal(signal.SIGALRM, on_alarm)
    except ValueError:
        return None


def _finding(result: TargetResult, data: bytes, kind: str, message: str) -> None:
    if len(result.findings) < 20:
        result.findings.append({"kind": kind, "message": message[:300], "input_hex": data.hex()})
