"""Real-time pacing benchmark of the motor emulator node behind a real CAN bus.

    python -m deploy.bench.emulator --duration 600 [--rate 1000] [--out FILE]

Starts, in a temporary directory, a python-can-remote server on 127.0.0.1, and the
emulator node as its own process (``python -m deploy.cli run motor_emul --config FILE``,
Zenoh on a free loopback port, multicast off). A client then sends MIT torque commands at
``--rate`` Hz on an absolute schedule for ``--duration`` seconds and times every reply.
Prints (and optionally writes) a JSON report: commands sent, replies, missed replies,
reply latency p50/p99/p99.9/max, late ticks, and the emulator's own counters.

Replies carry no sequence number, so they are matched to commands first-in first-out;
a command unanswered after ``--miss-after`` seconds counts as missed and leaves the queue.
Bounded in time (startup deadline, duration, shutdown deadline); every process it starts
is stopped by its handle in ``finally``. Not a unit test: it takes real time.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from collections import deque
from pathlib import Path
from typing import Any

import can
import numpy as np
import yaml

from deploy.bench.output import add_output_options, emit
from deploy.launch.endpoints import free_ports
from exolink import can_codec as cc
from exolink.can_bus import remote_channel_url, remote_server_command
from exolink.errors import ExoError

ROOT = Path(__file__).resolve().parents[2]  # the repository
STARTUP_TIMEOUT_S = 60.0


class BenchError(ExoError, RuntimeError):
    """The benchmark could not set up or run its processes."""


def _connect(url: str, deadline: float) -> can.BusABC:
    while True:
        try:
            return can.Bus(interface="remote", channel=url)
        except Exception as exc:  # noqa: BLE001 - the server is starting; retry to the deadline
            if time.monotonic() > deadline:
                raise BenchError(f"python-can-remote server at {url} never came up") from exc
            time.sleep(0.1)


def _stop(proc: subprocess.Popen[bytes] | None, timeout_s: float = 10.0) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=timeout_s)


def write_config(directory: Path, can_url: str, zenoh_port: int) -> Path:
    config = {
        "zenoh": {
            "mode": "peer",
            "listen": [f"tcp/127.0.0.1:{zenoh_port}"],
            "connect": [],
            "multicast_scouting": False,
        },
        "can": {"interface": "remote", "channel": can_url},
        "run": {"stats_dir": str(directory)},
    }
    path = directory / "emulator_bench.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def _percentiles_ms(latencies_s: list[float]) -> dict[str, float]:
    if not latencies_s:
        return {"p50_ms": math.nan, "p99_ms": math.nan, "p999_ms": math.nan, "max_ms": math.nan}
    ms = np.array(latencies_s) * 1e3
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "p999_ms": float(np.percentile(ms, 99.9)),
        "max_ms": float(ms.max()),
    }


def drive(
    bus: can.BusABC, duration_s: float, rate_hz: float, motor_id: int = 1, miss_after_s: float = 0.1
) -> dict[str, Any]:
    """Send MIT commands at ``rate_hz`` for ``duration_s`` and time the MIT replies."""
    ranges = cc.AK80_9_V1
    period = 1.0 / rate_hz
    outstanding: deque[float] = deque()
    latencies: list[float] = []
    sent = replies = sensors = missed = late_ticks = 0
    start = time.monotonic()
    end = start + duration_s
    tick = 0
    next_send = start
    while True:
        now = time.monotonic()
        if now >= next_send:
            if now >= end:
                break
            if now - next_send > 5 * period:
                late_ticks += 1
                next_send = now  # resynchronise instead of bursting to catch up
            t = now - start
            torque = 2.0 * math.sin(2 * math.pi * 1.0 * t)
            bus.send(
                can.Message(
                    arbitration_id=motor_id,
                    is_extended_id=False,
                    data=cc.encode_command(cc.MitCommand(0, 0, 0, 0, torque), ranges),
                )
            )
            outstanding.append(time.monotonic())
            sent += 1
            tick += 1
            next_send += period
        while outstanding and now - outstanding[0] > miss_after_s:
            outstanding.popleft()
            missed += 1
        msg = bus.recv(timeout=max(0.0, min(next_send - time.monotonic(), period)))
        if msg is None:
            continue
        received = time.monotonic()
        if msg.arbitration_id == cc.REPLY_ARBITRATION_ID:
            replies += 1
            if outstanding:
                latencies.append(received - outstanding.popleft())
        elif msg.arbitration_id == cc.torque_sensor_arbitration_id(motor_id):
            sensors += 1
    # Collect the tail: replies still in flight count, anything later is missed.
    tail_end = time.monotonic() + miss_after_s
    while outstanding and time.monotonic() < tail_end:
        msg = bus.recv(timeout=0.01)
        if msg is not None and msg.arbitration_id == cc.REPLY_ARBITRATION_ID:
            replies += 1
            latencies.append(time.monotonic() - outstanding.popleft())
    missed += len(outstanding)
    elapsed = time.monotonic() - start
    return {
        "duration_s": elapsed,
        "rate_hz": rate_hz,
        "commands_sent": sent,
        "achieved_rate_hz": sent / elapsed,
        "replies": replies,
        "sensor_frames": sensors,
        "missed_replies": missed,
        "missed_fraction": missed / max(sent, 1),
        "late_ticks": late_ticks,
        "latency": _percentiles_ms(latencies),
    }


def run_bench(
    duration_s: float, rate_hz: float = 1000.0, miss_after_s: float = 0.1
) -> dict[str, Any]:
    server = emulator = None
    with tempfile.TemporaryDirectory(prefix="exo-emulator-bench-") as tmp:
        directory = Path(tmp)
        can_port, zenoh_port = free_ports(2)
        url = remote_channel_url(can_port)
        config = write_config(directory, url, zenoh_port)
        log = (directory / "emulator.log").open("wb")
        try:
            server = subprocess.Popen(
                remote_server_command(can_port),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            deadline = time.monotonic() + STARTUP_TIMEOUT_S
            bus = _connect(url, deadline)
            try:
                emulator = subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "deploy.cli",
                        "run",
                        "motor_emul",
                        "--config",
                        str(config),
                    ],
                    cwd=ROOT,
                    stdout=log,
                    stderr=log,
                )
                _wait_for_emulator(bus, emulator, deadline)
                result = drive(bus, duration_s, rate_hz, miss_after_s=miss_after_s)
                bus.send(
                    can.Message(arbitration_id=1, data=cc.EXIT_MOTOR_MODE, is_extended_id=False)
                )
            finally:
                bus.shutdown()
            _stop(emulator)
            stats_file = directory / "motor_emul.json"
            if stats_file.exists():
                metrics = json.loads(stats_file.read_text()).get("metrics", {})
                result["emulator"] = {
                    k: metrics.get(k)
                    for k in (
                        "frames_received",
                        "frames_sent",
                        "handled",
                        "malformed",
                        "max_frame_processing_ms",
                        "watchdog_trips",
                        "send_errors",
                    )
                }
            result["emulator_exit_code"] = emulator.returncode
            return result
        except BaseException:
            log.flush()
            sys.stderr.write((directory / "emulator.log").read_text(errors="replace")[-4000:])
            raise
        finally:
            _stop(emulator)
            _stop(server)
            log.close()


def _wait_for_emulator(bus: can.BusABC, emulator: subprocess.Popen[bytes], deadline: float) -> None:
    """Send ENTER_MOTOR_MODE until the emulator replies (it then is in motor mode)."""
    while time.monotonic() < deadline:
        if emulator.poll() is not None:
            raise BenchError(f"the emulator exited early with code {emulator.returncode}")
        bus.send(can.Message(arbitration_id=1, data=cc.ENTER_MOTOR_MODE, is_extended_id=False))
        until = time.monotonic() + 0.2
        while time.monotonic() < until:
            msg = bus.recv(timeout=0.05)
            if msg is not None and msg.arbitration_id == cc.REPLY_ARBITRATION_ID:
                # Let in-flight replies to earlier attempts drain before timing starts.
                while bus.recv(timeout=0.2) is not None:
                    pass
                return
    raise BenchError("the emulator never replied to ENTER_MOTOR_MODE")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of commands")
    parser.add_argument("--rate", type=float, default=1000.0, help="command rate, Hz")
    parser.add_argument(
        "--miss-after", type=float, default=0.1, help="a reply later than this (s) counts as missed"
    )
    add_output_options(parser)
    args = parser.parse_args(argv)
    if not (0 < args.duration <= 24 * 3600 and 0 < args.rate <= 5000):
        parser.error("need 0 < duration <= 86400 s and 0 < rate <= 5000 Hz")
    result = run_bench(args.duration, args.rate, args.miss_after)
    emit(result, title="motor emulator pacing", out=args.out, as_json=args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
