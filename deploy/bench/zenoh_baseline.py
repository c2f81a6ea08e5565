"""A bare 3-hop Zenoh relay in Python: the floor the full chain's latency is judged by.

    python -m deploy.bench.zenoh_baseline [--seconds 10] [--rate 500] [--payload 80]

Four processes on 127.0.0.1 (multicast scouting off, explicit endpoints): a source
publishes ``--payload``-byte samples at ``--rate`` Hz, two relays each take a sample
and republish it at once, and a sink takes it in. Three hops, as IMU sample → phase
estimate → torque command (the last hop there is a CAN frame). Each sample carries its
source send time; the sink reports the source-to-sink latency percentiles. The same
session settings, publisher options and callback handling as the stack's nodes, and
none of their work: what is left over in ``exo bench``'s ratio is the stack's own.

Bounded: the source stops after ``--seconds``, every process is stopped by its handle
in ``finally``, and the whole run has a deadline.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from deploy.bench.output import add_output_options, emit
from exolink import keys

STAMP = struct.Struct("<q")
# The chain's own keys, published by the identities that own them, so that with access
# control on (``--access-control``) every hop passes the same rules as in the stack.
_DEVICE = keys.for_device()
KEYS = (_DEVICE.imu_frame, _DEVICE.phase("right"), _DEVICE.torque_state("right"))
IDENTITY_OF = {KEYS[0]: "imu_bridge", KEYS[1]: "phase", KEYS[2]: "torque", "sink": "monitor"}
# Set to the run's credentials file: every process authenticates and applies its rules.
CREDENTIALS_ENV = "EXO_BASELINE_CREDENTIALS"


def _session(
    listen: list[str], connect: list[str], identity: str, credentials: str | None = None
) -> Any:
    """A session as the stack's; with ``credentials`` (the relay processes get them in
    CREDENTIALS_ENV), authenticated as ``identity`` and applying its rules."""
    from exolink.access import read_password
    from exolink.config import ZenohConfig
    from exolink.zenoh_session import open_session

    if not credentials:
        return open_session(ZenohConfig(listen=listen, connect=connect))
    return open_session(
        ZenohConfig(
            listen=listen,
            connect=connect,
            identity=identity,
            password=read_password(Path(credentials).parent, identity),
            dictionary_file=credentials,
            access_control=True,
        )
    )


def _publisher(session: Any, key: str) -> Any:
    import zenoh

    # As TypedPublisher declares the stack's publishers.
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.DROP, express=False
    )


def run_relay(listen: str, connect: str, source_key: str, out_key: str, ready_file: str) -> None:
    """Take every sample on ``source_key`` and republish it unchanged on ``out_key``."""
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    with _session(
        [listen], [connect], IDENTITY_OF[out_key], os.environ.get(CREDENTIALS_ENV)
    ) as session:
        publisher = _publisher(session, out_key)
        subscriber = session.declare_subscriber(
            source_key, lambda sample: publisher.put(sample.payload.to_bytes())
        )
        Path(ready_file).write_text("ready")
        done.wait(300.0)
        subscriber.undeclare()


def run_sink(listen: str, source_key: str, ready_file: str, out_file: str) -> None:
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    latencies: list[int] = []

    def take(sample: Any) -> None:
        latencies.append(time.time_ns() - STAMP.unpack_from(sample.payload.to_bytes())[0])

    with _session([listen], [], IDENTITY_OF["sink"], os.environ.get(CREDENTIALS_ENV)) as session:
        subscriber = session.declare_subscriber(source_key, take)
        Path(ready_file).write_text("ready")
        done.wait(300.0)
        subscriber.undeclare()
    Path(out_file).write_text(json.dumps(latencies))


def measure(
    seconds: float = 10.0,
    rate_hz: float = 500.0,
    payload_bytes: int = 58,
    warmup_s: float = 1.0,
    access_control: bool = False,
) -> dict[str, Any]:
    """Run the four processes and return the latency percentiles (µs), counts and the
    CPU the relays and the sink took per sample. ``access_control``: every session
    authenticates with a fresh credential and applies its identity's rules."""
    import psutil

    from deploy.launch.endpoints import free_ports
    from exolink.access import write_credentials

    if not (0 < seconds <= 600 and 0 < rate_hz <= 10_000 and STAMP.size <= payload_bytes <= 65_000):
        raise ValueError("seconds in (0, 600], rate in (0, 10 kHz], payload 8 B-65 kB")
    ports = free_ports(3)
    endpoint = [f"tcp/127.0.0.1:{port}" for port in ports]
    python = [sys.executable, "-m", "deploy.bench.zenoh_baseline"]
    procs: list[subprocess.Popen[bytes]] = []
    cpu_s = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        ready = [Path(tmp) / f"ready{i}" for i in range(3)]
        out = Path(tmp) / "latencies.json"
        env = {k: v for k, v in os.environ.items() if k != CREDENTIALS_ENV}
        credentials = str(write_credentials(Path(tmp))) if access_control else None
        if credentials is not None:
            env[CREDENTIALS_ENV] = credentials
        try:
            # Sink first (it listens), then the relays, each connecting downstream (the
            # direction in which the stack's publishers open their links).
            procs.append(
                subprocess.Popen(
                    [*python, "--sink", endpoint[2], KEYS[2], str(ready[2]), str(out)], env=env
                )
            )
            procs.append(
                subprocess.Popen(
                    [*python, "--relay", endpoint[1], endpoint[2], KEYS[1], KEYS[2], str(ready[1])],
                    env=env,
                )
            )
            procs.append(
                subprocess.Popen(
                    [*python, "--relay", endpoint[0], endpoint[1], KEYS[0], KEYS[1], str(ready[0])],
                    env=env,
                )
            )
            deadline = time.monotonic() + 60.0
            while not all(r.exists() for r in ready):
                if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                    raise RuntimeError("the baseline relays did not come up")
                time.sleep(0.05)
            before = _cpu_s(procs, psutil)
            sent = _source(endpoint[0], seconds + warmup_s, rate_hz, payload_bytes, credentials)
            time.sleep(0.5)
            cpu_s = _cpu_s(procs, psutil) - before
        finally:
            for proc in procs:
                if proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)
            for proc in procs:
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        latencies = np.asarray(json.loads(out.read_text()) if out.exists() else [], float)
    skip = int(warmup_s * rate_hz)  # connection set-up and first batches
    steady = latencies[skip:] / 1e3
    result: dict[str, Any] = {
        "hops": 3,
        "rate_hz": rate_hz,
        "payload_bytes": payload_bytes,
        "seconds": seconds,
        "sent": sent,
        "received": int(latencies.size),
        "access_control": access_control,
        # Both relays and the sink, start-up excluded.
        "cpu_us_per_sample": cpu_s / latencies.size * 1e6 if latencies.size else None,
    }
    if steady.size:
        result.update(
            p50_us=float(np.percentile(steady, 50)),
            p99_us=float(np.percentile(steady, 99)),
            max_us=float(steady.max()),
        )
    return result


def _cpu_s(procs: list[subprocess.Popen[bytes]], psutil: Any) -> float:
    total = 0.0
    for proc in procs:
        times = psutil.Process(proc.pid).cpu_times()
        total += times.user + times.system
    return total


def _source(
    connect: str, seconds: float, rate_hz: float, payload_bytes: int, credentials: str | None
) -> int:
    padding = bytes(payload_bytes - STAMP.size)
    with _session([], [connect], IDENTITY_OF[KEYS[0]], credentials) as session:
        publisher = _publisher(session, KEYS[0])
        time.sleep(1.0)  # the first relay's subscription reaches this session
        period = 1.0 / rate_hz
        started = time.perf_counter()
        n = 0
        while True:
            target = started + n * period
            if target - started >= seconds:
                break
            delay = target - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            publisher.put(STAMP.pack(time.time_ns()) + padding)
            n += 1
        return n


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--relay":
        run_relay(*argv[1:6])
        return 0
    if argv and argv[0] == "--sink":
        run_sink(*argv[1:5])
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=500.0)
    parser.add_argument("--payload", type=int, default=58, help="bytes (an ImuFrame is 153)")
    parser.add_argument(
        "--access-control",
        action="store_true",
        help="every session authenticates and applies the stack's rules",
    )
    add_output_options(parser)
    args = parser.parse_args(argv)
    try:
        result = measure(args.seconds, args.rate, args.payload, access_control=args.access_control)
    except ValueError as exc:
        parser.error(str(exc))
    emit(result, title="3-hop Zenoh baseline", out=args.out, as_json=args.json)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())
