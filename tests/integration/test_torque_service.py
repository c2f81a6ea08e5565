"""The torque service as a real process: invalid phase input, and user commands.

Real processes on loopback: the python-can-remote bus, the motor emulator and the torque
service; the bus is read by an independent python-can client and every frame decoded.

* A NaN or out-of-range phase estimate never becomes a non-zero CAN command: the test
  plays the phase service (its liveliness token and topic), first with valid walking
  estimates, so the leg assists, then only invalid ones.
* ``exo torque disable / enable / status`` reach the service over its Zenoh queryable.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from deploy.launch.endpoints import free_ports, mesh
from exolink import keys
from exolink.can_codec import AK80_9_V1, decode_command
from exolink.config import ZenohConfig, dump_config, load_config
from exolink.errors import DecodeError
from exolink.messages import GaitState, PhaseEstimate, StatusReport
from exolink.zenoh_session import open_session
from tests.conftest import wait_until

DEVICE_KEYS = keys.for_device()

pytestmark = pytest.mark.integration
ENV = dict(os.environ)
RATE_HZ = 500


class BusTrace(threading.Thread):
    """Every MIT command to motor 1 with its receive time, and the special frames."""

    def __init__(self, channel: str) -> None:
        super().__init__(daemon=True)
        self.bus = can.Bus(interface="remote", channel=channel)
        self.commands: list[tuple[float, float]] = []
        self.specials: list[tuple[float, int]] = []  # (time, last byte: FC enter, FD exit)
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            frame = self.bus.recv(timeout=0.05)
            if frame is None or frame.arbitration_id != 1 or frame.dlc != 8:
                continue
            if frame.data[:7] == b"\xff" * 7:  # enter/exit/zero special frames
                self.specials.append((time.monotonic(), frame.data[7]))
                continue
            self.commands.append((time.monotonic(), decode_command(frame.data, AK80_9_V1).t_ff))


@pytest.fixture
def torque_stack(tmp_path: Path):
    zenoh_ports = free_ports(4)
    can_port = zenoh_ports.pop()
    endpoints = {
        name: f"tcp/127.0.0.1:{port}"
        for name, port in zip(("motor_emul", "torque", "tester"), zenoh_ports, strict=True)
    }
    channel = f"ws://127.0.0.1:{can_port}/"
    stats = tmp_path / "stats"
    stats.mkdir()
    procs: list[subprocess.Popen] = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "can_remote",
                "-i",
                "virtual",
                "-c",
                "exo",
                "-H",
                "127.0.0.1",
                "-p",
                str(can_port),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=ENV,
        )
    ]
    try:
        import socket

        def can_up() -> bool:
            with socket.socket() as s:
                return s.connect_ex(("127.0.0.1", can_port)) == 0

        assert wait_until(can_up, 30, 0.05), "CAN server never came up"
        for name in ("motor_emul", "torque"):
            config = load_config(
                overrides=["can.interface=remote", f"can.channel={channel}", "torque.sides=[right]"]
            )
            config.zenoh = mesh(endpoints, name)
            config.run.stats_dir = str(stats)
            path = tmp_path / f"{name}.json"
            dump_config(config, path)
            log = (tmp_path / f"{name}.log").open("w")
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-m", "deploy.cli", "run", name, "--config", str(path)],
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    env=ENV,
                )
            )
        # The tester links to both services itself (its endpoint list names them in the
        # order motor_emul, torque), so it can also reach torque's control queryable.
        tester = ZenohConfig(
            mode="peer",
            listen=[endpoints["tester"]],
            connect=[endpoints["motor_emul"], endpoints["torque"]],
        )
        yield channel, tester, stats
    finally:
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in reversed(procs):
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()


def _publish(session, key: str, estimates: list[PhaseEstimate], start_seq: int) -> int:
    publisher = session.declare_publisher(key)
    seq = start_seq
    next_t = time.monotonic()
    for estimate in estimates:
        seq += 1
        now_ns = time.time_ns()
        publisher.put(estimate.encode_with(seq, now_ns, now_ns))
        next_t += 1.0 / RATE_HZ
        time.sleep(max(0.0, next_t - time.monotonic()))
    publisher.undeclare()
    return seq


def test_invalid_phase_never_reaches_the_motor(torque_stack):
    channel, tester_zenoh, stats = torque_stack
    trace = BusTrace(channel)
    trace.start()
    session = open_session(tester_zenoh)
    malformed: list[int] = []
    transitions: list[tuple[str, str, str]] = []

    def on_status(sample) -> None:
        with contextlib.suppress(DecodeError, KeyError, ValueError):
            report = StatusReport.decode(bytes(sample.payload))
            malformed.append(int(report.counters["malformed"]))
            transitions.extend(
                (e["from_state"], e["to_state"], e["reason"])
                for e in report.events
                if e.get("kind") == "safety"
            )

    session.declare_subscriber(DEVICE_KEYS.status("torque"), on_status)
    try:
        token = session.liveliness().declare_token(DEVICE_KEYS.alive("phase"))

        def torque_alive() -> bool:
            replies = session.liveliness().get(DEVICE_KEYS.alive("torque"), timeout=0.5)
            return any(r.ok is not None for r in replies)

        assert wait_until(torque_alive, 60, 0.1), "torque service never became ready"
        valid = [
            PhaseEstimate(
                side="right",
                state=GaitState.WALKING,
                phase_pct=(100.0 * i / RATE_HZ) % 100.0,
                confidence=1.0,
                sim_time_s=i / RATE_HZ,
            )
            for i in range(int(1.5 * RATE_HZ))
        ]
        seq = _publish(session, DEVICE_KEYS.phase("right"), valid, 0)
        switched_at = time.monotonic()
        bad_values = [
            (math.nan, 1.0),
            (150.0, 1.0),
            (-5.0, 1.0),
            (100.0, 1.0),
            (math.inf, 1.0),
            (40.0, math.nan),
            (40.0, math.inf),
            (40.0, 7.0),
        ]
        invalid = [
            PhaseEstimate(
                side="right", state=GaitState.WALKING, phase_pct=p, confidence=c, sim_time_s=2.0
            )
            for _ in range(RATE_HZ // len(bad_values))
            for p, c in bad_values
        ]
        _publish(session, DEVICE_KEYS.phase("right"), invalid, seq)
        time.sleep(1.2)  # two status periods, so the counters include every estimate
        token.undeclare()
    finally:
        session.close()
        trace.stop.set()
        trace.join(timeout=5)
        trace.bus.shutdown()

    lsb = AK80_9_V1.lsb("t")
    assisting = [t for ts, t in trace.commands if ts < switched_at]
    assert max(abs(t) for t in assisting) > 1.0, "the leg never assisted on valid phase"
    # The last valid estimate is at most phase_timeout_s (30 ms) old before the torque
    # service stops using it; a tick and the bus add a few ms.
    late = [
        (round(ts - switched_at, 4), t)
        for ts, t in trace.commands
        if ts > switched_at + 0.060 and abs(t) > lsb
    ]
    after = [t for ts, t in trace.commands if ts > switched_at + 0.060]
    assert len(after) > 500, "the torque service stopped commanding (expected zeros)"
    assert not late, f"non-zero torque commanded from invalid phase: {late[:5]}"

    # Every safety transition is published on exo/status/torque as it happens.
    assert ("STANDBY", "ASSIST", "fresh walking phase") in transitions, transitions
    assert ("ASSIST", "STANDBY", "phase stale") in transitions, transitions
    assert malformed and malformed[-1] >= 0.9 * len(invalid), (
        f"torque counted {malformed[-1:]} malformed estimates of {len(invalid)} sent"
    )


def _exo_torque(action: str, endpoint: str, *, check: bool = True) -> str:
    result = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "torque", action, "--connect", endpoint],
        capture_output=True,
        text=True,
        timeout=60,
        env=ENV,
        check=False,
    )
    assert result.returncode == 0 or not check, result.stdout + result.stderr
    return result.stdout


def test_disable_and_enable_over_zenoh(torque_stack):
    channel, tester_zenoh, _ = torque_stack
    torque_endpoint = tester_zenoh.connect[1]  # mesh order: motor_emul, torque
    trace = BusTrace(channel)
    trace.start()
    try:
        assert wait_until(
            lambda: "right: STANDBY" in _exo_torque("status", torque_endpoint, check=False), 60, 0.5
        ), "torque service never reached STANDBY"
        assert "disabling" in _exo_torque("disable", torque_endpoint)
        assert wait_until(
            lambda: "right: DISABLED" in _exo_torque("status", torque_endpoint), 10, 0.2
        )
        disabled_at = time.monotonic()
        assert "enabling" in _exo_torque("enable", torque_endpoint)
        assert wait_until(
            lambda: "right: STANDBY" in _exo_torque("status", torque_endpoint), 10, 0.2
        )
    finally:
        trace.stop.set()
        trace.join(timeout=5)
        trace.bus.shutdown()
    exits = [t for t, code in trace.specials if code == 0xFD]
    enters = [t for t, code in trace.specials if code == 0xFC and t > disabled_at]
    zeros = [t for t, code in trace.specials if code == 0xFE and t > disabled_at]
    assert exits and enters, trace.specials
    assert not zeros, "a re-enable must keep the first zero"


def test_a_foreign_frame_to_our_motor_faults_the_leg(torque_stack):
    """Another node's SET_ZERO to our motor: FAULT at once, a named safety event, and
    no torque after it (acceptance of the Hardening issue, item 4)."""
    channel, tester_zenoh, _ = torque_stack
    torque_endpoint = tester_zenoh.connect[1]
    session = open_session(tester_zenoh)
    transitions: list[tuple[str, str, str]] = []

    def on_status(sample) -> None:
        with contextlib.suppress(DecodeError, KeyError, ValueError):
            report = StatusReport.decode(bytes(sample.payload))
            transitions.extend(
                (e["from_state"], e["to_state"], e["reason"])
                for e in report.events
                if e.get("kind") == "safety"
            )

    session.declare_subscriber(DEVICE_KEYS.status("torque"), on_status)
    trace = BusTrace(channel)
    trace.start()
    intruder = can.Bus(interface="remote", channel=channel)
    try:
        assert wait_until(
            lambda: "right: STANDBY" in _exo_torque("status", torque_endpoint, check=False), 60, 0.5
        ), "torque service never reached STANDBY"
        sent_at = time.monotonic()
        intruder.send(
            can.Message(arbitration_id=1, data=b"\xff" * 7 + b"\xfe", is_extended_id=False)
        )
        assert wait_until(lambda: "right: FAULT" in _exo_torque("status", torque_endpoint), 10, 0.2)
        assert wait_until(lambda: any(to == "FAULT" for _, to, _ in transitions), 5, 0.05)
    finally:
        intruder.shutdown()
        session.close()
        trace.stop.set()
        trace.join(timeout=5)
        trace.bus.shutdown()
    fault = next(reason for _, to, reason in transitions if to == "FAULT")
    assert fault == "foreign frame for this motor: SET_ZERO to motor 1"
    lsb = AK80_9_V1.lsb("t")
    assert not [t for ts, t in trace.commands if ts > sent_at + 0.05 and abs(t) > lsb]
    # The service left motor mode (EXIT, 0xFD) after the fault.
    assert any(ts > sent_at and code == 0xFD for ts, code in trace.specials)
