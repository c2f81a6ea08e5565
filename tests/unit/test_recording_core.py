"""The recorder's sans-I/O core, its schemas and recovery, on real MCAP files (no sockets)."""

from __future__ import annotations

import math
import re
import struct
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from deploy.recording.core import CanFrameIn, KeySequence, RecordingCore
from deploy.recording.mcap_writer import FastMcapWriter
from deploy.recording.recovery import recover
from deploy.recording.trace import HopTracer
from deploy.recording.validate import validate
from exolink import keys
from exolink.messages import (
    MESSAGE_TYPES,
    AssistState,
    GaitTruth,
    ImuSample,
    PhaseEstimate,
    TorqueRef,
    decode_any,
)
from exolink.recording.reading import iter_messages
from exolink.recording.schemas import (
    RAW_SCHEMA_NAME,
    STRUCT_SCHEMAS,
    original_payload,
)

DEVICE_KEYS = keys.for_device()

ROS1_SIZES = {
    "uint8": 1,
    "int8": 1,
    "uint16": 2,
    "int16": 2,
    "uint32": 4,
    "int32": 4,
    "uint64": 8,
    "int64": 8,
    "float32": 4,
    "float64": 8,
    "bool": 1,
}


@pytest.mark.parametrize("schema_id", sorted(MESSAGE_TYPES))
def test_ros1_schema_describes_the_struct_layout_byte_for_byte(schema_id: int) -> None:
    text = STRUCT_SCHEMAS[schema_id].data.decode()
    size = 0
    for line in text.splitlines():
        if not line or line.startswith("#") or "=" in line:
            continue  # comments and constants take no bytes
        match = re.fullmatch(r"(\w+)(?:\[(\d+)\])? (\w+)", line)
        assert match, line
        size += ROS1_SIZES[match[1]] * int(match[2] or 1)
    msg_type = MESSAGE_TYPES[schema_id]
    assert size == struct.calcsize("<HBBIqq") + msg_type._BODY.size


def test_sequence_gaps_restarts_late_starts_and_reorders_are_told_apart() -> None:
    seq = KeySequence()
    for n in (5, 6, 7, 10, 11, 1, 2, 4, 3, 6):
        seq.observe(n)
    # 8, 9 lost in the first run; 3 only late; 5 lost in the second run
    assert (seq.first_seq, seq.gaps, seq.restarts, seq.out_of_order) == (5, 3, 1, 1)


def _write(
    path: Path, chunk_size: int = 4096, fast: bool = True
) -> tuple[FastMcapWriter | Writer, RecordingCore, object]:
    """The recorder's writer (or, fast=False, the mcap package's own)."""
    stream = path.open("wb")
    writer: FastMcapWriter | Writer = (
        FastMcapWriter(stream, chunk_size=chunk_size)
        if fast
        else Writer(stream, chunk_size=chunk_size, compression=CompressionType.LZ4)
    )
    writer.start(profile="exo")
    return writer, RecordingCore(writer, can_channel="test", can_names={1: "MIT_COMMAND_1"}), stream


def _imu(seq: int) -> bytes:
    sample = ImuSample(
        side="left",
        segment="thigh",
        sim_time_s=seq / 500,
        gyro=(0.1 * seq, math.nan if seq == 3 else -0.2, 1e-7),
        accel=(9.81, 0, 0),
    )
    return sample.encode_with(seq, 1_000 + seq, 900 + seq)


@pytest.mark.parametrize("fast", [True, False], ids=["fast-writer", "mcap-writer"])
def test_recorded_payloads_come_back_bit_identical_and_undecodable_ones_are_kept(
    tmp_path: Path, fast: bool
) -> None:
    path = tmp_path / "r.mcap"
    writer, core, stream = _write(path, fast=fast)
    payloads = [(DEVICE_KEYS.imu("left", "thigh"), _imu(n)) for n in range(1, 201)]
    payloads.append((DEVICE_KEYS.phase("left"), b"not a message"))
    truth = GaitTruth(side="right", walking=False, phase_pct=math.nan).encode_with(1, 5, 5)
    payloads.append((DEVICE_KEYS.truth("right"), truth))
    for i, (key, payload) in enumerate(payloads):
        core.on_payload(key, payload, 10_000 + i)
    core.on_can(CanFrameIn(20_000, 1, bytes(range(8))))
    writer.finish()
    stream.close()  # type: ignore[attr-defined]
    back = list(iter_messages(path))
    assert [(m.topic, m.payload()) for m in back if not m.is_can] == payloads
    assert back[200].schema == RAW_SCHEMA_NAME
    assert math.isnan(decode_any(back[201].data).phase_pct)  # type: ignore[attr-defined]
    frame = back[-1].json()
    assert (frame["arbitration_id"], frame["data_hex"], frame["name"]) == (
        1,
        "0001020304050607",
        "MIT_COMMAND_1",
    )
    result = validate(path)
    assert result["ok"], result["problems"]
    assert result["topics"][DEVICE_KEYS.imu("left", "thigh")]["last_seq"] == 200
    # The mcap package's indexed reader agrees (summary, chunk and message indexes).
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == len(back)
        indexed = [m.data for _, _, m in reader.iter_messages(log_time_order=True)]
    assert indexed == [m.data for m in back]


def test_recovery_restores_every_whole_chunk_of_a_cut_file(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    writer, core, stream = _write(path)
    for n in range(1, 3001):
        core.on_payload(DEVICE_KEYS.imu("left", "thigh"), _imu(n), 10_000 + n)
        if n % 100 == 0:
            writer.flush()  # what the recorder does every flush period
    stream.flush()  # type: ignore[attr-defined]
    full = path.read_bytes()  # no summary, no footer: the state a SIGKILL leaves
    stream.close()  # type: ignore[attr-defined]
    for cut in (len(full), len(full) - 1, len(full) * 2 // 3, len(full) // 3):
        path.write_bytes(full[:cut])
        assert not validate(path)["ok"]
        fixed = tmp_path / f"fixed-{cut}.mcap"
        result = recover(path, fixed)
        assert not result.was_complete
        check = validate(fixed)
        assert check["ok"], check["problems"]
        seqs = [decode_any(m.data).seq for m in iter_messages(fixed)]
        assert seqs == list(range(1, len(seqs) + 1))
        if cut == len(full):
            assert len(seqs) == 3000
        assert len(seqs) >= 3000 * cut / len(full) - 200  # at most a chunk or two lost


def test_trace_takes_the_first_command_from_each_estimate() -> None:
    tracer = HopTracer()
    ms = 1_000_000
    phase = PhaseEstimate(side="right", seq=1, stamp_ns=3 * ms, origin_ns=1 * ms)
    ref = TorqueRef(side="right", assist_state=AssistState.ASSIST)
    # The torque reference may be received before the estimate it was computed from.
    tracer.on_message(ref.with_header(seq=1, stamp_ns=4 * ms, origin_ns=1 * ms), 0)
    tracer.on_message(phase, 0)
    tracer.on_message(ref.with_header(seq=2, stamp_ns=5 * ms, origin_ns=1 * ms), 0)
    result = tracer.result()
    assert result["imu_to_phase"]["p50"] == 2.0
    assert result["imu_to_can"]["count"] == 1 and result["imu_to_can"]["p50"] == 3.0
    assert result["phase_to_torque"]["p50"] == 1.0


def test_raw_payload_schema_round_trips() -> None:
    from exolink.recording.schemas import raw_message

    assert original_payload(RAW_SCHEMA_NAME, raw_message(b"\x00\xffabc")) == b"\x00\xffabc"


def test_check_reads_the_true_standing_intervals_back_from_the_truth_topics(tmp_path: Path) -> None:
    path = tmp_path / "stop.mcap"
    writer, core, stream = _write(path)
    # 500 Hz truth per leg: walking, a stand from 8.0 s to 10.0 s, walking again.
    for n in range(1, 6001):
        t = n / 500
        walking = not 8.0 <= t < 10.0
        for side in ("left", "right"):
            message = GaitTruth(
                side=side,
                sim_time_s=t,
                walking=walking,
                phase_pct=(t * 100) % 100 if walking else math.nan,
            )
            core.on_payload(DEVICE_KEYS.truth(side), message.encode_with(n, n, n), n)
    writer.finish()
    stream.close()  # type: ignore[attr-defined]
    result = validate(path)
    assert result["ok"], result["problems"]
    assert result["truth"]["messages"] == 12000
    for side in ("left", "right"):
        [(start, end)] = result["truth"]["standing_intervals_s"][side]
        assert start == pytest.approx(8.0) and end == pytest.approx(10.0)


def test_a_recording_of_two_devices_is_checked_traced_and_tagged_per_device(
    tmp_path: Path,
) -> None:
    from deploy.recording.trace import trace
    from exolink.messages import PhaseEstimate, TorqueState

    path = tmp_path / "fleet.mcap"
    writer, core, stream = _write(path)
    devices = {name: keys.for_device(name) for name in ("exo1", "exo2")}
    for n in range(1, 101):
        for name, device in devices.items():
            # exo2 loses seq 50 of its phase: the loss is exo2's alone.
            if not (name == "exo2" and n == 50):
                estimate = PhaseEstimate(side="left")
                core.on_payload(
                    device.phase("left"),
                    estimate.encode_with(n, n * 1_000_000 + 300_000, n * 1_000_000),
                    n * 1_000_000 + 400_000,
                )
            state = TorqueState(side="left")
            stamp = n * 1_000_000 + (700_000 if name == "exo1" else 900_000)
            core.on_payload(
                device.torque_state("left"),
                state.encode_with(n, stamp, n * 1_000_000),
                stamp + 50_000,
            )
    writer.finish()
    stream.close()  # type: ignore[attr-defined]

    with path.open("rb") as recorded:
        summary = make_reader(recorded).get_summary()
    assert summary is not None
    tagged = {c.topic: c.metadata.get("device") for c in summary.channels.values()}
    assert tagged == {
        key: name
        for name, device in devices.items()
        for key in (device.phase("left"), device.torque_state("left"))
    }
    both = validate(path)
    assert not both["ok"]
    assert both["devices"] == {
        "exo1": {"messages": 200, "sequence_gaps": 0},
        "exo2": {"messages": 199, "sequence_gaps": 1},
    }
    assert any("exo2 1" in problem for problem in both["problems"])
    alone = validate(path, "exo1")
    assert alone["ok"], alone["problems"]
    assert set(alone["topics"]) == {
        devices["exo1"].phase("left"),
        devices["exo1"].torque_state("left"),
    }
    assert not validate(path, "exo3")["ok"]

    hops = trace(path)
    assert hops["devices"]["exo1"]["imu_to_can"]["p50"] == pytest.approx(0.7)
    assert hops["devices"]["exo2"]["imu_to_can"]["p50"] == pytest.approx(0.9)
    # Matched within each device: exo2's estimates never pair with exo1's commands.
    assert hops["hops_ms"]["imu_to_can"]["count"] == 100 + 99
    assert trace(path, "exo2")["devices"] == {}
    assert trace(path, "exo2")["hops_ms"]["phase_to_torque"]["p50"] == pytest.approx(0.6)
