"""Every process can die: SIGKILL of each mid-walk, SIGSTOP of phase and torque.

Each row is one bilateral `exo up` run on a CAN channel of its own, the bus recorded by
python-can's own logger (tests/e2e/can_trace.py). Measured from the trace: when both
motors' commands reach 0 after the event, and that no non-zero command follows; where
the torque service itself dies, when the emulated driver's watchdog zeroes the current
(the emulator reports each trip with its time). docs/safety.md has the table of a run.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from exolink.can_codec import AK80_9_V1
from exolink.can_loopback import INTERFACE_NAME as LOOPBACK
from exolink.can_loopback import live_clients
from tests.conftest import unique_can_channel, wait_until
from tests.e2e.can_trace import ENV, EXO, LOGGER_NICE, CanTrace, exo_up_with_trace, read_trace

pytestmark = pytest.mark.e2e

EVENT_AT_S = 5.0
DURATION_S = 9.0
PAUSE_S = 2.0
MOTORS = (1, 2)
# Acceptance (Hardening issue): where the torque service lives, its commands reach 0
# this fast; where it dies, the driver's watchdog zeroes the current this fast.
ZERO_WHERE_TORQUE_LIVES_S = 0.020
ZERO_BY_WATCHDOG_S = 0.060
LSB = AK80_9_V1.lsb("t")


def _scenario(tmp: Path, action: str, service: str) -> Path:
    extra = f", duration_s: {PAUSE_S}" if action == "pause" else ""
    path = tmp / f"{action}-{service}.yaml"
    path.write_text(f"""\
name: {action}-{service}
description: Walk at 1.0 m/s; {action} {service} at {EVENT_AT_S} s.
duration_s: {DURATION_S}
seed: 0
gait: {{speed_mps: 1.0}}
events:
  - {{t: {EVENT_AT_S}, action: {action}, service: {service}{extra}}}
""")
    return path


def _event_time(report: dict, what: str, service: str) -> float:
    return next(
        e["t_wall_s"] for e in report["events"] if e["event"] == what and e["service"] == service
    )


EXIT_MOTOR_MODE = 0xFD


def _zero_after(trace: CanTrace, motor_id: int, t_s: float) -> float:
    """When the motor was first told 0 after ``t_s``: a zero command, or leaving motor
    mode (the driver zeroes its current); inf: never."""
    zero = (ts for ts, tau in trace.commands.get(motor_id, []) if ts > t_s and abs(tau) <= LSB)
    exits = (
        ts for ts, code in trace.specials.get(motor_id, []) if ts > t_s and code == EXIT_MOTOR_MODE
    )
    return min((*zero, *exits), default=float("inf"))


def _assisting_before(trace: CanTrace, motor_id: int, t_s: float) -> bool:
    return (
        max(
            (abs(tau) for ts, tau in trace.commands.get(motor_id, []) if t_s - 1.0 < ts < t_s),
            default=0.0,
        )
        > 1.0
    )


def _others_exited_cleanly(report: dict, dead: str) -> None:
    for name, entry in report["services"].items():
        if name != dead:
            assert entry["exit_code"] == 0, (name, entry)


ROWS_WHERE_TORQUE_LIVES = [
    ("kill", "phase"),
    ("kill", "imu_bridge"),
    ("kill", "motor_emul"),
    ("pause", "phase"),
]


# The host's rare stall (docs/performance.md, round 5: one of 10-131 ms per few minutes
# of running, seen at the same moments by an idle real-time witness above the chain).
# A run that had one may be repeated once; the
# repeat is judged like any run, so a reaction that is slow by itself still fails.
OWN_RARE_STALL_MS = 50.0


def _slowest_zero_s(trace: CanTrace, at: float) -> float:
    return max(_zero_after(trace, motor, at) - at for motor in MOTORS)


@pytest.mark.parametrize("action, service", ROWS_WHERE_TORQUE_LIVES)
def test_the_torque_command_reaches_zero_within_20_ms(tmp_path, action, service):
    event = f"{'killed' if action == 'kill' else 'paused'} by scenario"
    for attempt in range(2):
        report, trace, output = exo_up_with_trace(
            tmp_path / f"run{attempt}", "--scenario", str(_scenario(tmp_path, action, service))
        )
        at = _event_time(report, event, service)
        stall_ms = report["timing"]["torque_loop"]["max_lateness_ms"]
        slowest = _slowest_zero_s(trace, at)
        if slowest <= ZERO_WHERE_TORQUE_LIVES_S or stall_ms <= OWN_RARE_STALL_MS:
            break
        print(
            f"attempt {attempt}: zero after {1e3 * slowest:.1f} ms in a run whose torque "
            f"loop stalled {stall_ms:.1f} ms (the stack's open rare stall); repeating once"
        )
    resumed = _event_time(report, "resumed", service) if action == "pause" else float("inf")
    loop = report["timing"]["torque_loop"]
    # By design, a torque loop that itself froze (by more than half the phase timeout)
    # gives the estimates one more timeout before it calls them stale: it cannot tell
    # an estimator that stopped from one it did not get to read (docs/torque.md, "A
    # host that freezes the loop"). Only then is the zero allowed that much later.
    froze = (
        loop["max_lateness_ms"] > 9.0 and at <= (loop["max_lateness_wall_s"] or 0.0) <= at + 0.040
    )
    allowed = ZERO_WHERE_TORQUE_LIVES_S + (loop["max_lateness_ms"] / 1e3 if froze else 0.0)
    for motor in MOTORS:
        assert _assisting_before(trace, motor, at), (motor, output[-2000:])
        zero = _zero_after(trace, motor, at)
        print(
            f"{action} {service}: motor {motor} commanded 0 after "
            f"{1e3 * (zero - at):.1f} ms"
            + (f" (the loop froze {loop['max_lateness_ms']:.1f} ms in the window)" if froze else "")
        )
        assert zero - at <= allowed, (motor, zero - at, loop)
        late = [
            (round(ts - at, 4), tau)
            for ts, tau in trace.commands[motor]
            if zero < ts < resumed and abs(tau) > LSB
        ]
        assert not late, f"non-zero torque after the zero: {late[:5]}"
    entry = report["services"][service]
    if action == "kill":
        assert entry["killed_by_scenario"], entry
    if service != "motor_emul":  # without its actuator, the torque service faults
        _others_exited_cleanly(report, service)
    assert report["aborted"] is None or action == "kill", report["aborted"]


@pytest.mark.parametrize("action", ["kill", "pause"])
def test_when_torque_dies_the_drivers_watchdog_zeroes_the_current_within_60_ms(tmp_path, action):
    report, trace, output = exo_up_with_trace(
        tmp_path, "--scenario", str(_scenario(tmp_path, action, "torque"))
    )
    at = _event_time(report, f"{'killed' if action == 'kill' else 'paused'} by scenario", "torque")
    trips = report["can"]["emulator"]["watchdog_trips_wall_s"]
    for motor in MOTORS:
        assert _assisting_before(trace, motor, at), (motor, output[-2000:])
        tripped = [t for t in trips.get(str(motor), []) if t > at - 0.01]
        assert tripped, (motor, trips)
        print(
            f"{action} torque: motor {motor}'s watchdog zeroed the current "
            f"{1e3 * (tripped[0] - at):.1f} ms after"
        )
        assert tripped[0] - at <= ZERO_BY_WATCHDOG_S
    if action == "kill":
        assert report["services"]["torque"]["killed_by_scenario"]
        for name in ("imu_bridge", "phase", "motor_emul", "optimizer"):
            assert report["services"][name]["exit_code"] == 0, name


def test_when_the_can_bus_server_dies_the_drivers_watchdogs_zero_the_current(tmp_path):
    """The bus server exists with the ``remote`` interface only. Its death takes every
    client's bus: the torque service can send nothing, so the drivers' watchdogs are what
    zero the current; the emulator runs on without its bus, as a driver whose bus is
    cut does, and nothing else dies."""
    run_dir = tmp_path / "run"
    result = subprocess.run(
        [
            *EXO,
            "up",
            "--scenario",
            str(_scenario(tmp_path, "kill", "can_bus")),
            "--run-dir",
            str(run_dir),
            "--set",
            "can.interface=remote",
            "--set",
            "can.channel=ws://127.0.0.1:0/",
        ],
        capture_output=True,
        text=True,
        timeout=180,
        env=ENV,
        check=False,
    )
    assert result.returncode == 0, result.stdout[-3000:]
    report = json.loads((run_dir / "report.json").read_text())
    kill = next(
        e
        for e in report["events"]
        if e["event"] == "killed by scenario" and e["service"] == "can_bus"
    )
    signalled = kill["signalled_wall_s"]  # the server was dead by then
    trips = report["can"]["emulator"]["watchdog_trips_wall_s"]
    for motor in MOTORS:
        tripped = [t for t in trips.get(str(motor), []) if t > kill["t_wall_s"] - 0.01]
        assert tripped, (motor, trips)
        print(
            f"kill can_bus: motor {motor}'s watchdog zeroed the current "
            f"{1e3 * (tripped[0] - signalled):.1f} ms after the signal "
            f"({1e3 * (tripped[0] - kill['t_wall_s']):.1f} ms after the launcher's stamp)"
        )
        assert tripped[0] - signalled <= ZERO_BY_WATCHDOG_S
    assert report["can"]["emulator"]["bus_lost_wall_s"] is not None
    assert report["can"]["server"] == {"exit_code": -signal.SIGKILL, "killed_by_scenario": True}
    # Both legs were assisting, and fault on the bus frames that stopped: the driver's
    # replies, or the torque sensor's frames when the server died between a reply and
    # the sensor frame that follows it (both streams stop; the first one overdue names
    # the fault).
    transitions = [
        (e["side"], e["to_state"], e["reason"]) for e in report["torque"]["safety_events"]
    ]
    for side in ("left", "right"):
        assert (side, "ASSIST", "fresh walking phase") in transitions, transitions
        assert {(side, "FAULT", "CAN replies stale"), (side, "FAULT", "torque sensor stale")} & set(
            transitions
        ), transitions
    for name, entry in report["services"].items():
        assert entry["exit_code"] == 0, (name, entry)
    assert report["aborted"] is None


@pytest.mark.parametrize("service", ["optimizer", "recorder"])
def test_an_observer_or_the_optimizer_dying_changes_nothing_for_the_wearer(tmp_path, service):
    args = ["--record", str(tmp_path / "r.mcap")] if service == "recorder" else []
    report, trace, output = exo_up_with_trace(
        tmp_path, "--scenario", str(_scenario(tmp_path, "kill", service)), *args
    )
    at = _event_time(report, "killed by scenario", service)
    assert report["services"][service]["killed_by_scenario"]
    for motor in MOTORS:
        # Assistance goes on: the second after the kill still assists.
        assert _assisting_before(trace, motor, at + 1.0), motor
    _others_exited_cleanly(report, service)


def test_when_the_launcher_dies_every_service_stops_and_the_motors_get_zero(tmp_path):
    """The launcher is the run's supervisor; its death (SIGKILL: no cleanup of its own)
    stops each service at once (PR_SET_PDEATHSIG), the torque service with a hard zero
    and an exit from motor mode, not a fade."""
    channel = unique_can_channel("launcher-kill")
    trace_path = tmp_path / "trace.log"
    logger = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", LOOPBACK, "-c", channel, "-f", str(trace_path)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=ENV,
    )
    stack = None
    try:
        assert wait_until(lambda: live_clients(channel), 60, 0.02)
        os.setpriority(os.PRIO_PROCESS, logger.pid, LOGGER_NICE)
        stack = subprocess.Popen(
            [
                *EXO,
                "up",
                "--scenario",
                "walk-1.0",
                "--duration",
                "30",
                "--run-dir",
                str(tmp_path / "run"),
                "--set",
                f"can.channel={channel}",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=ENV,
        )
        launcher = psutil.Process(stack.pid)

        def streaming() -> bool:
            return (tmp_path / "run" / "logs" / "imu_bridge.log").exists() and "streaming" in (
                tmp_path / "run" / "logs" / "imu_bridge.log"
            ).read_text()

        assert wait_until(streaming, 120, 0.1), "the stack never streamed"
        time.sleep(3.0)  # assisting by now
        services = launcher.children(recursive=True)
        killed_at = time.time()
        stack.send_signal(signal.SIGKILL)
        stack.wait(timeout=10)
        # (Their exit codes are their dead parent's to read; their logs say how they ended.)
        _gone, alive = psutil.wait_procs(services, timeout=15)
        assert not alive, (
            "left running after the launcher died: "
            f"{[(p.pid, ' '.join(p.cmdline()[-4:])) for p in alive]}"
        )
    finally:
        logger.send_signal(signal.SIGINT)
        logger.wait(timeout=20)
        if stack is not None and stack.poll() is None:
            stack.kill()
    trace = read_trace(trace_path)
    for motor in MOTORS:
        assert _assisting_before(trace, motor, killed_at), motor
        zero = _zero_after(trace, motor, killed_at)
        print(f"launcher killed: motor {motor} commanded 0 after {1e3 * (zero - killed_at):.1f} ms")
        assert zero - killed_at <= ZERO_WHERE_TORQUE_LIVES_S
        assert not trace.nonzero_commands_after(motor, zero)
    log = (tmp_path / "run" / "logs" / "torque.log").read_text()
    assert "supervisor gone" in log, log[-2000:]
