"""``exo bench``: medians and tails of the hot paths, and the full chain's latency.

Each micro-benchmark times single calls with ``perf_counter_ns`` and reports p50/p99
(medians are robust on a noisy shared machine). The full-chain entry runs a real
``exo up`` and reports the per-sample IMU → CAN latency measured by the torque service.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from exolink import keys
from exolink.config import ImuBridgeConfig


def time_calls(fn: Callable[[], object], iterations: int, warmup: int = 200) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    samples = np.empty(iterations)
    for i in range(iterations):
        start = time.perf_counter_ns()
        fn()
        samples[i] = time.perf_counter_ns() - start
    us = samples / 1e3
    return {
        "p50_us": float(np.percentile(us, 50)),
        "p99_us": float(np.percentile(us, 99)),
        "mean_us": float(us.mean()),
        "iterations": iterations,
    }


def bench_messages(n: int) -> dict[str, Any]:
    from exolink.messages import IMU_SENSORS, ImuFrame, PhaseEstimate

    imu = ImuFrame.from_sensors(
        1.0, {ch: ((0.1, 0.2, 0.3), (0.0, 9.8, 0.1)) for ch in IMU_SENSORS}
    ).with_header(seq=1, stamp_ns=1)
    phase = PhaseEstimate(side="left", phase_pct=42.0, seq=1, stamp_ns=1)
    imu_bytes, phase_bytes = imu.encode(), phase.encode()
    return {
        "imu_frame_encode": time_calls(imu.encode, n),
        "imu_frame_decode": time_calls(lambda: ImuFrame.decode(imu_bytes), n),
        "phase_decode": time_calls(lambda: PhaseEstimate.decode(phase_bytes), n),
    }


def bench_can_codec(n: int) -> dict[str, Any]:
    from exolink.can_codec import (
        AK80_9_V1,
        MitCommand,
        MitReply,
        decode_reply,
        encode_command,
        encode_reply,
    )

    cmd = MitCommand(0.0, 0.0, 0.0, 0.0, 5.25)
    reply = encode_reply(MitReply(1, 0.3, 1.2, 5.0, 30, 0), AK80_9_V1)
    return {
        "encode_command": time_calls(lambda: encode_command(cmd, AK80_9_V1), n),
        "decode_reply": time_calls(lambda: decode_reply(reply, AK80_9_V1), n),
    }


def bench_phase(quick: bool) -> dict[str, Any]:
    """Every estimator through its live ``update()`` path, batch 1 (services/phase/bench)."""
    from offline.phase.bench import bench_phase_inference

    result = bench_phase_inference(quick=quick)
    # Flatten to the table's {label: {p50_us, p99_us}} shape; keep the full detail too.
    for name, entry in list(result.items()):
        if isinstance(entry, dict) and "p50" in entry:
            result[f"{name}_per_sample"] = {"p50_us": entry["p50"], "p99_us": entry["p99"]}
            until = entry.get("until_estimate_us")
            if until is not None:  # a fallback's: what the estimate waits for
                result[f"{name}_until_estimate"] = {"p50_us": until["p50"], "p99_us": until["p99"]}
    return result


def bench_torque_controller(n: int) -> dict[str, Any]:
    from exolink.can_codec import MitReply
    from exolink.messages import PhaseEstimate
    from services.torque.controller import ControllerParams, LegController, LegInputs

    ctl = LegController("right", ControllerParams())
    ctl.enable(0.0)
    clock = {"t": 0.0}
    reply = MitReply(1, 0.0, 0.0, 0.0, 30, 0)

    def one() -> None:
        clock["t"] += 0.001
        t = clock["t"]
        phase = PhaseEstimate(phase_pct=(t * 100.0) % 100.0)
        ctl.step(t, 0.001, LegInputs(phase, t, 1.0, t, reply, t))

    return {"controller_step": time_calls(one, n)}


def bench_emulator(n: int) -> dict[str, Any]:
    try:
        from exolink.can_codec import AK80_9_V1, MitCommand, encode_command
        from services.motor_emul.core import MotorEmulatorCore
    except ImportError as exc:
        return {"skipped": f"emulator not available: {exc}"}
    from exolink.can_codec import ENTER_MOTOR_MODE

    core = MotorEmulatorCore.default()
    for motor_id in (1, 2):  # both motors in motor mode: the full firmware + physics path
        core.handle_frame(0.0, motor_id, ENTER_MOTOR_MODE)
    frame = encode_command(MitCommand(0.0, 0.0, 0.0, 0.0, 3.0), AK80_9_V1)
    clock = {"t": 0.0}

    def one_ms() -> None:
        clock["t"] += 0.001
        core.advance_to(clock["t"])
        core.handle_frame(clock["t"], 1, frame)
        core.handle_frame(clock["t"], 2, frame)

    result = time_calls(one_ms, n)
    result["real_time_factor"] = 1000.0 / result["p50_us"]
    return {"emulator_1ms_step": result}


def bench_optimizer() -> dict[str, Any]:
    try:
        from services.optimizer.solver import sweep  # type: ignore[attr-defined]
    except ImportError as exc:
        return {"skipped": f"optimizer not available: {exc}"}
    times = []
    for _ in range(3):
        start = time.perf_counter()
        sweep(np.arange(10.0, 100.5, 1.0))
        times.append(time.perf_counter() - start)
    return {"sweep_10_100_step1_s": {"median": float(np.median(times)), "runs": times}}


def bench_torque_loop(quick: bool) -> dict[str, Any]:
    """Closed-loop bandwidth at 16 N·m (deploy/bench/torque_bandwidth.py), the open-loop torque-mode
    bandwidth of the emulated actuator, and its unpowered backdrive torque."""
    from deploy.bench.torque_bandwidth import closed_loop_bandwidth, slew_limited_bandwidth_hz
    from exolink.config import load_config
    from offline.motor_emul.characterise import backdrive_rms, torque_chirp_bandwidth

    config = load_config()
    duration = 4.0 if quick else 8.0
    closed = closed_loop_bandwidth(config, duration_s=duration)
    jittered = closed_loop_bandwidth(config, duration_s=duration, reply_delay_ticks=(1, 3))
    wearing = closed_loop_bandwidth(
        config, duration_s=duration, max_rate_nm_per_s=config.torque.max_rate_nm_per_s
    )
    backdrive = backdrive_rms(strides=5 if quick else 10)
    return {
        "closed_loop_16nm": {k: v for k, v in closed.to_dict().items() if k != "gain_curve"},
        "closed_loop_16nm_bandwidth_hz": closed.result.bandwidth_hz,
        "closed_loop_16nm_reply_jitter_1_3_ticks_hz": jittered.result.bandwidth_hz,
        "closed_loop_16nm_wearing_rate_limit_hz": wearing.result.bandwidth_hz,
        "slew_limit_16nm_hz": slew_limited_bandwidth_hz(16.0, config.torque.max_rate_nm_per_s),
        "open_loop_torque_mode_16nm_hz": torque_chirp_bandwidth(
            duration_s=4.0 if quick else 6.0
        ).bandwidth_hz,
        "backdrive_rms_nm_at_1mps": backdrive.rms_nm,
    }


# The full stack's traffic per second at the default rates (walk-1.0, both legs, torque
# 1 kHz): one IMU frame, 2 truth and 2 phase topics at the IMU rate, one TorqueState per
# leg at 1 kHz, and per command a command, a reply and a torque-sensor CAN frame (the
# truths and torque states leave in batches, so this bounds the recorder from above).
IMU_RATE_HZ = ImuBridgeConfig().rate_hz
STACK_ZENOH_MSGS_PER_S = 5 * round(IMU_RATE_HZ) + 2 * 1000
STACK_CAN_FRAMES_PER_S = 2 * 3 * 1000


def bench_recorder(seconds_of_traffic: float) -> dict[str, Any]:
    """The recorder's own work per message (header check, sequence book, MCAP record,
    LZ4 chunks) on the stack's traffic mix, into a real file: what it needs of a core.
    Receiving from Zenoh and the CAN server comes on top (see docs/recording.md)."""
    import os

    from deploy.recording.core import CanFrameIn, RecordingCore
    from deploy.recording.mcap_writer import FastMcapWriter
    from exolink.can_codec import AK80_9_V1, MitCommand, MitReply, encode_command, encode_reply
    from exolink.messages import (
        IMU_SENSORS,
        GaitTruth,
        ImuFrame,
        PhaseEstimate,
        TorqueState,
    )

    frame = ImuFrame.from_sensors(
        0.0, {ch: ((0.1, 0.2, 0.3), (0.0, 9.8, 0.1)) for ch in IMU_SENSORS}
    )
    device = keys.for_device()
    per_imu_tick = [
        (device.imu_frame, frame),
        *((device.truth(s), GaitTruth(side=s)) for s in keys.LEG_SIDES),
        *((device.phase(s), PhaseEstimate(side=s, phase_pct=42.0)) for s in keys.LEG_SIDES),
    ]
    per_torque_tick = [(device.torque_state(s), TorqueState(side=s)) for s in keys.LEG_SIDES]
    command = encode_command(MitCommand(0.0, 0.0, 0.0, 0.0, 3.0), AK80_9_V1)
    reply = encode_reply(MitReply(1, 0.3, 1.2, 3.0, 30, 0), AK80_9_V1)
    sensor = bytes(8)
    ticks = round(seconds_of_traffic * 1000)
    seqs: dict[str, int] = {}

    def payload(key: str, message: Any, now: int) -> bytes:
        seqs[key] = seqs.get(key, 0) + 1
        return message.encode_with(seqs[key], now, now)

    # Encoding belongs to the publishers: prepare the traffic before timing.
    traffic: list[tuple[str, bytes] | CanFrameIn] = []
    imu_every = round(1000 / IMU_RATE_HZ)  # torque ticks per IMU frame
    for tick in range(ticks):
        now = 1_000_000 * tick
        if tick % imu_every == 0:
            traffic += [(k, payload(k, m, now)) for k, m in per_imu_tick]
        traffic += [(k, payload(k, m, now)) for k, m in per_torque_tick]
        for motor in (1, 2):
            traffic += [
                CanFrameIn(now, motor, command),
                CanFrameIn(now + 300_000, 0, reply),
                CanFrameIn(now + 310_000, 0x100 + motor, sensor),
            ]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        with path.open("wb") as stream:
            writer = FastMcapWriter(stream)
            writer.start(profile="exo")
            core = RecordingCore(writer, can_channel="bench")
            flush_every = 50  # ticks: the recorder's 50 ms flush period
            cpu0, wall0 = time.process_time(), time.perf_counter()
            for i, item in enumerate(traffic):
                if isinstance(item, CanFrameIn):
                    core.on_can(item)
                else:
                    core.on_payload(item[0], item[1], i)
                if i % (flush_every * 20) == 0:
                    writer.flush()
            writer.finish()
            cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        size = os.path.getsize(path)
    messages = len(traffic)
    needed = STACK_ZENOH_MSGS_PER_S + STACK_CAN_FRAMES_PER_S
    capacity = messages / cpu
    return {
        "messages": messages,
        "seconds_of_traffic": seconds_of_traffic,
        "cpu_us_per_message": 1e6 * cpu / messages,
        "wall_s": wall,
        "capacity_msgs_per_s_of_cpu": capacity,
        "stack_rate_msgs_per_s": needed,
        "core_share_at_stack_rate": needed / capacity,
        "mb_per_s_of_traffic": size / 1e6 / seconds_of_traffic,
        "gaps": core.sequences.total_gaps,
    }


def bench_full_chain(
    duration_s: float, estimator: str = "oscillator", rt_throttling: str = "keep"
) -> dict[str, Any]:
    from deploy.launch.stack import UpOptions
    from deploy.launch.up import up

    with tempfile.TemporaryDirectory() as tmp:
        report, code = up(
            UpOptions(
                scenario="walk-1.0",
                duration_s=duration_s,
                run_dir=Path(tmp) / "run",
                overrides=[f"can.channel=bench-{os.getpid()}", f"phase.estimator={estimator}"],
                rt_throttling=rt_throttling,
            )
        )
    timing = report.get("timing", {})
    return {
        "exit_code": code,
        "imu_to_can_ms": report["latency_ms"],
        "can": {k: report["can"].get(k) for k in ("commands_sent", "replies_received", "timeouts")},
        "tracking_error_pct": report["torque"]["rms_error_pct_of_peak"],
        "estimator": estimator,
        "imu_overruns": timing.get("imu_overruns"),
        "torque_loop": timing.get("torque_loop"),
        "rt_throttling": timing.get("rt_throttling"),
        "cpu_s": timing.get("cpu_s"),
        "stack_cpu_cores": timing.get("stack_cpu_cores"),
        "cpu_per_unit": cpu_per_unit(report),
    }


def cpu_per_unit(report: dict[str, Any]) -> dict[str, float | None]:
    """µs of CPU per unit of work, from a run's report (start-up included, so an upper
    bound): per 1-ms tick per leg (torque, emulator), per IMU frame (imu_bridge, phase),
    per CAN frame (the bus server; exo-loopback has none)."""
    cpu = report.get("timing", {}).get("cpu_s") or {}
    loop = report.get("timing", {}).get("torque_loop") or {}
    legs = len(report.get("torque", {}).get("per_side") or {}) or None
    ticks = loop.get("ticks")
    # The IMU frames of the run: as published, else as many as the default rate makes.
    published = (report.get("messages") or {}).get("published") or {}
    device = keys.for_device(report.get("device", keys.DEFAULT_DEVICE))
    frames = published.get(device.imu_frame) or report.get("duration_s", 0) * IMU_RATE_HZ or None
    can = report.get("can", {})
    can_frames = (can.get("commands_sent") or 0) + 2 * (can.get("replies_received") or 0)

    def per(name: str, units: float | None) -> float | None:
        seconds = cpu.get(name)
        return None if seconds is None or not units else seconds / units * 1e6

    return {
        "torque_us_per_tick_per_leg": per("torque", ticks * legs if ticks and legs else None),
        "emulator_us_per_tick_per_leg": per("motor_emul", ticks * legs if ticks and legs else None),
        "imu_bridge_us_per_imu_frame": per("imu_bridge", frames),
        "phase_us_per_imu_frame": per("phase", frames),
        "bus_server_us_per_can_frame": per("can_bus", can_frames) if "can_bus" in cpu else 0.0,
        "launcher_us_per_imu_frame": per("launcher", frames),
    }


def bench_zenoh_baseline(seconds: float) -> dict[str, Any]:
    from deploy.bench.zenoh_baseline import measure
    from exolink.messages import ImuFrame

    size = len(ImuFrame().encode())  # the chain's first hop carries IMU frames
    # The stack's sessions authenticate and apply access rules (exolink/access.py), so
    # the relay the chain is judged by does too; the open relay beside it is what the
    # access control costs.
    guarded = measure(seconds, IMU_RATE_HZ, size, access_control=True)  # the chain's rate
    open_ = measure(seconds, IMU_RATE_HZ, size, access_control=False)
    cost: dict[str, Any] = {}
    if guarded.get("cpu_us_per_sample") and open_.get("cpu_us_per_sample"):
        cost["cpu_us_per_sample"] = guarded["cpu_us_per_sample"] - open_["cpu_us_per_sample"]
        cost["cpu_ratio"] = guarded["cpu_us_per_sample"] / open_["cpu_us_per_sample"]
    if guarded.get("p50_us") is not None and open_.get("p50_us") is not None:
        cost["p50_delta_us"] = guarded["p50_us"] - open_["p50_us"]
    return {"zenoh_3hop": guarded, "zenoh_3hop_open": open_, "access_control_cost": cost}


def run_benchmarks(
    *, quick: bool = False, console: Console | None = None, rt_throttling: str = "keep"
) -> dict[str, Any]:
    console = console or Console()
    n = 2_000 if quick else 20_000
    results: dict[str, Any] = {
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor(),
            "quick": quick,
        }
    }
    steps: list[tuple[str, Callable[[], dict[str, Any]]]] = [
        ("messages", lambda: bench_messages(n)),
        ("can_codec", lambda: bench_can_codec(n)),
        ("phase", lambda: bench_phase(quick)),
        ("torque", lambda: bench_torque_controller(n)),
        ("emulator", lambda: bench_emulator(n // 4)),
        ("optimizer", bench_optimizer),
        ("torque_loop", lambda: bench_torque_loop(quick)),
        ("recorder", lambda: bench_recorder(2.0 if quick else 20.0)),
        # The bare relay right before the chain, in the same invocation, so their ratio
        # compares two measurements of the same hour on the same machine.
        ("baseline", lambda: bench_zenoh_baseline(5.0 if quick else 15.0)),
        ("full_chain", lambda: bench_full_chain(5.0 if quick else 20.0, "lstm", rt_throttling)),
    ]
    for name, step in steps:
        console.print(f"[bold]bench[/] {name} …")
        results[name] = step()
    table = Table(title="exo bench")
    table.add_column("benchmark")
    table.add_column("p50 [µs]", justify="right")
    table.add_column("p99 [µs]", justify="right")
    for group, entries in results.items():
        if not isinstance(entries, dict):
            continue
        for label, value in entries.items():
            if isinstance(value, dict) and "p50_us" in value:
                table.add_row(
                    f"{group}.{label}", f"{value['p50_us']:.1f}", f"{value['p99_us']:.1f}"
                )
    sweep = results["optimizer"].get("sweep_10_100_step1_s")
    if sweep:
        table.add_row("optimizer.sweep_10_100_kg_step_1 [s]", f"{sweep['median']:.3f}", "")
    loop = results["torque_loop"]
    table.add_row(
        "torque_loop.closed_loop_bandwidth_16nm [Hz]",
        f"{loop['closed_loop_16nm_bandwidth_hz']:.1f}",
        "",
    )
    table.add_row(
        "torque_loop.backdrive_rms_1mps [N m]", f"{loop['backdrive_rms_nm_at_1mps']:.2f}", ""
    )
    rec = results["recorder"]
    table.add_row("recorder.cpu_per_message [µs]", f"{rec['cpu_us_per_message']:.1f}", "")
    table.add_row(
        "recorder.core_share_at_stack_rate [%]", f"{100 * rec['core_share_at_stack_rate']:.1f}", ""
    )
    latency = results["full_chain"].get("imu_to_can_ms", {})
    if latency.get("imu_to_can_p50") is not None:
        table.add_row(
            "full_chain.imu_to_can",
            f"{latency['imu_to_can_p50'] * 1e3:.0f}",
            f"{latency['imu_to_can_p99'] * 1e3:.0f}",
        )
    base = results["baseline"]["zenoh_3hop"]
    # The baseline's own row comes from the loop above.
    if base.get("p50_us") is not None and latency.get("imu_to_can_p50") is not None:
        ratios = {
            "p50": latency["imu_to_can_p50"] * 1e3 / base["p50_us"],
            "p99": latency["imu_to_can_p99"] * 1e3 / base["p99_us"],
        }
        results["full_chain"]["ratio_to_baseline"] = ratios
        table.add_row("full_chain / baseline [×]", f"{ratios['p50']:.2f}", f"{ratios['p99']:.2f}")
    cost = results["baseline"].get("access_control_cost", {})
    if cost.get("cpu_us_per_sample") is not None:
        table.add_row(
            "access_control.cpu_per_sample_3_hops [µs]", f"{cost['cpu_us_per_sample']:.1f}", ""
        )
    for label, value in results["full_chain"].get("cpu_per_unit", {}).items():
        if value is not None:
            table.add_row(f"cpu.{label} [µs]", f"{value:.1f}", "")
    cores = results["full_chain"].get("stack_cpu_cores")
    if cores is not None:
        table.add_row("full_chain.stack_cpu_cores", f"{cores:.2f}", "")
    console.print(table)
    return results
