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
    payloads = [(keys.imu("left", "thigh"), _imu(n)) for n in range(1, 201)]
    payloads.append((keys.phase("left"), b"not a message"))
    truth = GaitTruth(side="right", walking=False, phase_pct=math.nan).encode_with(1, 5, 5)
    payloads.append((keys.truth("right"), truth))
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
    assert result["topics"][keys.imu("left", "thigh")]["last_seq"] == 200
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
        core.on_payload(keys.imu("left", "thigh"), _imu(n), 10_000 + n)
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
            core.on_payload(keys.truth(side), message.encode_with(n, n, n), n)
    writer.finish()
    stream.close()  # type: ignore[attr-defined]
    result = validate(path)
    assert result["ok"], result["problems"]
    assert result["truth"]["messages"] == 12000
    for side in ("left", "right"):
        [(start, end)] = result["truth"]["standing_intervals_s"][side]
        assert start == pytest.approx(8.0) and end == pytest.approx(10.0)
