"""CPU and latency of a CAN server for python-can's remote interface, at the stack's load.

    python -m deploy.bench.can_server [--server exo-relay|python-can-remote|both]
                                      [--duration 20] [--rate 1000] [--listeners 1]

Starts the server on a free loopback port, then, as the stack does, an "actuator"
client that answers every command frame with two frames (MIT reply and torque
sensor) and a "controller" client that sends a command at ``--rate`` Hz on an
absolute schedule and times the first answer. ``--listeners`` more clients only
read, as the recorder does. Prints JSON: frames relayed, server CPU seconds (user
+ system, from /proc) per 1000 frames and in % of one CPU, and the round-trip
p50 / p99 / max. Bounded: every process and thread it starts is stopped by its
handle in ``finally``. Not a unit test: it takes real time, on a noisy host.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np
import psutil

from deploy.bench.output import add_output_options, emit
from deploy.launch.endpoints import free_ports, wait_for_port
from exolink.can_bus import CAN_SERVERS, remote_channel_url, remote_server_command

ROOT = Path(__file__).resolve().parents[2]  # the repository
COMMAND_ID, REPLY_ID, SENSOR_ID = 0x001, 0x000, 0x101


def _actuator(channel: str, stop: threading.Event) -> None:
    bus = can.Bus(interface="remote", channel=channel)
    try:
        while not stop.is_set():
            msg = bus.recv(0.2)
            if msg is not None and msg.arbitration_id == COMMAND_ID:
                bus.send(can.Message(arbitration_id=REPLY_ID, data=bytes(6), is_extended_id=False))
                bus.send(can.Message(arbitration_id=SENSOR_ID, data=bytes(8), is_extended_id=False))
    finally:
        bus.shutdown()


def _listener(channel: str, stop: threading.Event, counts: list[int]) -> None:
    bus = can.Bus(interface="remote", channel=channel)
    try:
        while not stop.is_set():
            if bus.recv(0.2) is not None:
                counts[0] += 1
    finally:
        bus.shutdown()


def bench_server(server: str, duration_s: float, rate_hz: float, listeners: int) -> dict[str, Any]:
    [port] = free_ports(1)
    proc = subprocess.Popen(
        remote_server_command(port, "bench", server),
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    stop = threading.Event()
    threads: list[threading.Thread] = []
    heard = [0]
    try:
        if not wait_for_port(port, 15.0):
            raise RuntimeError(f"{server} did not open port {port}")
        channel = remote_channel_url(port)
        threads.append(threading.Thread(target=_actuator, args=(channel, stop), daemon=True))
        threads += [
            threading.Thread(target=_listener, args=(channel, stop, heard), daemon=True)
            for _ in range(listeners)
        ]
        for t in threads:
            t.start()
        controller = can.Bus(interface="remote", channel=channel)
        time.sleep(0.5)  # every client connected and through its bus request
        server_proc = psutil.Process(proc.pid)
        before = server_proc.cpu_times()
        round_trips: list[float] = []
        missed = 0
        period = 1.0 / rate_hz
        start = time.perf_counter()
        n = 0
        try:
            while time.perf_counter() - start < duration_s:
                n += 1
                sent = time.perf_counter()
                controller.send(
                    can.Message(arbitration_id=COMMAND_ID, data=bytes(8), is_extended_id=False)
                )
                got = 0
                while got < 2:
                    msg = controller.recv(0.05)
                    if msg is None:
                        missed += 1
                        break
                    if got == 0:
                        round_trips.append((time.perf_counter() - sent) * 1e3)
                    got += 1
                wait = start + n * period - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
            elapsed = time.perf_counter() - start
            after = server_proc.cpu_times()
        finally:
            controller.shutdown()
        cpu_s = (after.user - before.user) + (after.system - before.system)
        frames = n * 3
        rt = np.asarray(round_trips)
        return {
            "server": server,
            "duration_s": round(elapsed, 2),
            "commands": n,
            "frames": frames,
            "listeners": listeners,
            "listener_frames": heard[0],
            "missed_answers": missed,
            "server_cpu_s": round(cpu_s, 2),
            "server_cpu_pct_of_one_cpu": round(100 * cpu_s / elapsed, 1),
            "server_cpu_ms_per_1000_frames": round(1e3 * cpu_s / frames * 1000, 2),
            "round_trip_ms": {
                "p50": round(float(np.percentile(rt, 50)), 3),
                "p99": round(float(np.percentile(rt, 99)), 3),
                "max": round(float(rt.max()), 3),
            }
            if rt.size
            else None,
        }
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=2.0)
        proc.send_signal(2)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        "python -m deploy.bench.can_server",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--server", choices=[*CAN_SERVERS, "both"], default="both")
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--listeners", type=int, default=1)
    add_output_options(parser)
    args = parser.parse_args(argv)
    if not (0 < args.duration <= 3600 and 0 < args.rate <= 5000 and 0 <= args.listeners <= 8):
        parser.error("need 0 < duration <= 3600 s, 0 < rate <= 5000 Hz and 0-8 listeners")
    servers = list(CAN_SERVERS) if args.server == "both" else [args.server]
    results = [bench_server(s, args.duration, args.rate, args.listeners) for s in servers]
    if len(results) == 2 and results[0]["server_cpu_s"]:
        ratio = results[1]["server_cpu_s"] / results[0]["server_cpu_s"]
        results.append({"cpu_ratio_stock_over_relay": round(ratio, 2)})
    emit(results, title="CAN bus server", out=args.out, as_json=args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
