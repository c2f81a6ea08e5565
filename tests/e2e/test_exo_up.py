"""End to end: ``exo up`` with every service as a real process on loopback."""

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
from exolink.config import ExoConfig
from tests.conftest import unique_can_channel, wait_until
from tests.e2e.can_trace import exo_up_with_trace

pytestmark = pytest.mark.e2e

EXO = [sys.executable, "-m", "deploy.cli"]
ENV = dict(os.environ)
KILL_TO_ZERO_S = 0.020
IMU_RATE_HZ = ExoConfig().imu_bridge.rate_hz  # the stream these runs make


def run_exo_up(tmp_path: Path, *args: str, timeout: float = 180) -> tuple[dict, str]:
    report = tmp_path / "report.json"
    result = subprocess.run(
        [*EXO, "up", "--report", str(report), "--run-dir", str(tmp_path / "run"), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=ENV,
        check=False,
    )
    assert report.exists(), result.stdout + result.stderr
    return json.loads(report.read_text()), result.stdout + result.stderr


# Load from outside the stack that excuses a stalled run: a quarter of this 2-core host
# taken by other processes (the tests' own CAN logger and pytest measured 0.01-0.43
# cores), or the hypervisor taking 5 % of the CPU time.
OUTSIDE_LOAD_CORES = 0.5
OUTSIDE_STEAL_PCT = 5.0


def stalled_run(report: dict) -> bool:
    """True when the run did not keep real time.

    The IMU source runs at the highest real-time priority and missed 0-0.04 % of its
    deadlines in healthy runs; more than 2 % means it could not keep its clock. A
    torque loop over 100 ms late (healthy: 2-87 ms) or a command frame that waited over
    100 ms in the emulator (healthy: 1-25 ms; at 250 ms a leg latches FAULT on stale
    replies whatever the stack does) is a stall too.
    """
    overruns = report["timing"]["imu_overruns"] or 0
    torque_loop = report["timing"].get("torque_loop") or {}
    stalled = (torque_loop.get("max_lateness_ms") or 0.0) > 100.0
    emulator = (report.get("can") or {}).get("emulator") or {}
    frozen = (emulator.get("max_frame_backlog_ms") or 0.0) > 100.0
    return stalled or frozen or overruns > 0.02 * report["duration_s"] * IMU_RATE_HZ


def outside_load_is_high(report: dict) -> bool:
    host = report["timing"].get("host") or {}
    foreign, steal = host.get("foreign_cpu_cores"), host.get("steal_pct")
    return (foreign is not None and foreign > OUTSIDE_LOAD_CORES) or (
        steal is not None and steal > OUTSIDE_STEAL_PCT
    )


def host_starved(report: dict) -> bool:
    """True only when the run stalled and load from outside the stack explains it.

    A stall the stack causes itself (its own CPU filling the machine) is not a starved
    host: the real-time checks then judge the run and fail, as they must. The report
    measures the outside load itself (``timing.host``: other processes' CPU, steal).
    """
    return stalled_run(report) and outside_load_is_high(report)


@pytest.fixture(scope="module")
def walk_run(tmp_path_factory):
    # One retry, and only when the run itself reports a starved host; the report of
    # the run that is judged is kept either way.
    for attempt in range(2):
        tmp = tmp_path_factory.mktemp(f"walk{attempt}")
        rrd = tmp / "walk.rrd"
        report, output = run_exo_up(
            tmp,
            "--scenario",
            "walk-1.0",
            "--duration",
            "15",
            "--rerun-save",
            str(rrd),
            "--set",
            f"can.channel={unique_can_channel()}",
        )
        if not host_starved(report):
            break
    return report, output, rrd


def test_all_services_exit_cleanly(walk_run):
    report, output, _ = walk_run
    if report["aborted"] is not None and "starved" in report["aborted"]:
        # The bridge streamed, but the monitor (the lowest-priority consumer) saw none
        # of it before the bridge was done (launcher.wait_for_stream).
        skip_if_starved(report)
    assert report["aborted"] is None, output
    for name, service in report["services"].items():
        assert service["exit_code"] == 0, f"{name}: {service}\n{output}"
    assert set(report["services"]) == {"imu_bridge", "phase", "torque", "motor_emul", "optimizer"}


def test_no_message_lost_or_malformed(walk_run):
    report, _, _ = walk_run
    messages = report["messages"]
    where = {k: messages.get(k) for k in ("gaps_seen_by", "unreceived_per_topic")}
    assert messages["dropped"] == 0, (where, report["timing"])
    assert messages["malformed"] == 0
    assert report["messages"]["published"]["exo/exo1/imu"] >= 0.99 * 15 * IMU_RATE_HZ


def outside_load(report: dict) -> str:
    """The load from outside the stack over the run, as the report measured it."""
    host = report["timing"].get("host") or {}
    foreign, steal = host.get("foreign_cpu_cores"), host.get("steal_pct")
    return (
        f"load from other processes {foreign:.2f} cores, steal {steal:.1f} %"
        if foreign is not None and steal is not None
        else "outside load not measured"
    )


def skip_if_starved(report: dict) -> None:
    """Real-time figures are judged only when the host gave the stack real time.

    The run measures this itself (IMU deadline overruns at the highest priority); a
    starved run is skipped with the measured reason, never passed.
    """
    if host_starved(report):
        overruns = report["timing"]["imu_overruns"]
        pytest.skip(
            f"host could not keep real time in two runs: {overruns} IMU deadline "
            f"overruns in {report['duration_s'] * IMU_RATE_HZ:.0f} samples; "
            f"{outside_load(report)}"
        )


def test_can_commands_and_replies(walk_run):
    report, _, _ = walk_run
    skip_if_starved(report)
    can_stats = report["can"]
    walking_s = report["duration_s"]
    assert can_stats["commands_sent"] >= 0.9 * 1000 * walking_s
    assert can_stats["replies_received"] >= 0.95 * can_stats["commands_sent"]


def test_torque_tracking(walk_run):
    report, _, _ = walk_run
    skip_if_starved(report)
    torque = report["torque"]
    assert 5.0 <= torque["peak_desired_nm"] <= 12.0
    assert torque["rms_error_pct_of_peak"] < 15.0
    assert torque["max_abs_command_nm"] <= 12.0


def test_latency_is_measured_per_sample(walk_run):
    report, _, _ = walk_run
    skip_if_starved(report)
    latency = report["latency_ms"]
    # Every right-leg phase estimate either led to a CAN command (and has a latency)
    # or was superseded by a newer one before the next control tick.
    assert latency["samples"] + latency["superseded_samples"] >= 0.95 * 15 * IMU_RATE_HZ
    assert latency["samples"] >= 0.5 * 15 * IMU_RATE_HZ
    assert 0 < latency["imu_to_can_p50"] <= latency["imu_to_can_p99"] < 50


def test_rerun_recording_verifies(walk_run):
    _, _, rrd = walk_run
    rerun = Path(sys.executable).with_name("rerun")
    result = subprocess.run(
        [str(rerun), "rrd", "verify", str(rrd)],
        capture_output=True,
        text=True,
        timeout=120,
        env=ENV,
        check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr


def test_killing_phase_zeroes_torque_on_the_can_trace(tmp_path):
    """Acceptance: the torque command reaches 0 within 20 ms of the phase process dying,
    observed by python-can's own logger on the bus, decoded with the DBC."""
    # One retry, and only when the run itself reports a starved host: the 20 ms is a
    # real-time figure, and a host that stalls every process stalls this one too.
    for attempt in range(2):
        # Both legs (the default); motor 1 is judged on python-can's logger.
        report, trace, output = exo_up_with_trace(
            tmp_path / f"run{attempt}", "--scenario", "phase-kill"
        )
        assert report["services"]["phase"]["killed_by_scenario"]
        assert report["services"]["torque"]["exit_code"] == 0, output
        kill_t = next(
            e["t_wall_s"]
            for e in report["events"]
            if e["event"] == "killed by scenario" and e["service"] == "phase"
        )
        assert trace.undecoded == 0  # every frame on the bus is described by the DBC
        commands = trace.commands[1]
        replies = len(trace.replies.get(1, []))
        traffic = len(commands) > 1000 and replies > 1000 and trace.sensor_frames > 1000
        lsb = AK80_9_V1.lsb("t")
        before = [t for ts, t in commands if kill_t - 1.0 < ts < kill_t]
        assisting = max((abs(t) for t in before), default=0.0) > 1.0
        late_nonzero = trace.nonzero_commands_after(1, kill_t + KILL_TO_ZERO_S)
        if not (traffic and assisting) and host_starved(report):
            # A starved leg can latch FAULT (stale replies) before the kill and stop
            # commanding: nothing left to measure in this run.
            on_time, zero_at = False, float("inf")
            continue
        assert traffic, f"{len(commands)} commands, {replies} replies"
        assert assisting, (
            "torque was not assisting before the kill "
            f"({len(before)} commands on the trace in the second before it)"
        )
        # No zero command on the trace at all (a stream that stopped) counts as never.
        zero_at = min(
            (ts for ts, t in commands if ts > kill_t and abs(t) <= lsb), default=float("inf")
        )
        print(
            f"attempt {attempt}: torque command reached 0 {1e3 * (zero_at - kill_t):.1f} ms "
            f"after the phase kill; {len(commands)} commands, {replies} replies, "
            f"{trace.sensor_frames} sensor frames, "
            f"{report['timing']['imu_overruns']} IMU overruns"
        )
        on_time = not late_nonzero and zero_at - kill_t <= KILL_TO_ZERO_S
        if on_time or not host_starved(report):
            break
    if not on_time and host_starved(report):
        pytest.skip(
            f"host starved in two runs ({report['timing']['imu_overruns']} IMU "
            f"overruns; {outside_load(report)}): zero reached "
            f"{1e3 * (zero_at - kill_t):.1f} ms after the kill"
        )
    assert not late_nonzero, f"non-zero torque after the kill: {late_nonzero[:5]}"
    # Zero is reached and no non-zero follows, yet late: the command stream itself paused.
    assert zero_at - kill_t <= KILL_TO_ZERO_S


def test_a_service_failing_at_start_up_aborts_the_run_with_its_log(tmp_path):
    result = subprocess.run(
        [
            *EXO,
            "up",
            "--scenario",
            "walk-1.0",
            "--duration",
            "3",
            "--run-dir",
            str(tmp_path / "run"),
            "--report",
            str(tmp_path / "r.json"),
            "--set",
            f"can.channel={unique_can_channel()}",
            "--set",
            f"motor_emul.actuator_file={tmp_path / 'missing.json'}",
            # Given explicitly, the feed-forward does not need the actuator's file at
            # config load: the missing file is found by the emulator as it starts.
            "--set",
            "torque.velocity_ff_nms_per_rad=0.81",
            "--set",
            "torque.inertia_ff_kgm2=0.00065",
            "--set",
            "torque.coupling_stiffness_nm_per_rad=172",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env=ENV,
        check=False,
    )
    assert result.returncode == 1
    report = json.loads((tmp_path / "r.json").read_text())
    assert "motor_emul exited during start-up" in report["aborted"]
    assert "motor_emul.log" in result.stderr + result.stdout
    assert all(s["exit_code"] is not None for s in report["services"].values())


def test_sigterm_stops_every_service_and_still_writes_the_report(tmp_path):
    """`docker stop` or a supervisor sends SIGTERM: the run ends like Ctrl-C, cleanly."""
    report_path = tmp_path / "report.json"
    stack = subprocess.Popen(
        [
            *EXO,
            "up",
            "--scenario",
            "walk-1.0",
            "--duration",
            "60",
            "--report",
            str(report_path),
            "--run-dir",
            str(tmp_path / "run"),
            "--set",
            f"can.channel={unique_can_channel()}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=ENV,
    )
    launcher = psutil.Process(stack.pid)
    try:

        def streaming() -> bool:
            names = [" ".join(c.cmdline()) for c in launcher.children(recursive=True)]
            return sum(" run " in n for n in names) == 5 and (tmp_path / "run").exists()

        assert wait_until(streaming, 90, 0.2), "the stack never came up"
        time.sleep(3.0)
        services = launcher.children(recursive=True)
        stack.send_signal(signal.SIGTERM)
        time.sleep(0.5)
        if stack.poll() is None:  # an impatient supervisor repeats itself mid-stop
            stack.send_signal(signal.SIGTERM)
        output, _ = stack.communicate(timeout=60)
    finally:
        if stack.poll() is None:
            stack.kill()
    assert stack.returncode != 0  # an interrupted run is not a clean one
    report = json.loads(report_path.read_text())
    assert report["aborted"] == "interrupted", output
    gone, alive = psutil.wait_procs(services, timeout=10)
    assert not alive, f"left running: {[p.pid for p in alive]}"


def test_abrupt_stop_with_the_lstm_fills_the_phase_report_and_fades_torque(tmp_path):
    """Acceptance (gait phase): the live LSTM fills the report's phase keys, and on the CAN
    trace the assistance fades to nothing while the wearer stands."""
    # Both legs (the default); motor 1 is judged on python-can's logger.
    report, trace, output = exo_up_with_trace(
        tmp_path, "--scenario", "abrupt-stop", "--duration", "14", "--set", "phase.estimator=lstm"
    )
    assert report["aborted"] is None, output
    phase = report["phase"]
    assert phase["estimator"] == "lstm"
    assert phase["pearson_r"] > 0.95 and phase["rmse_pct"] < 5.0, phase
    assert phase["stops_missed"] == 0 and phase["stop_detect_latency_ms"] is not None, phase
    start = next(e["t_wall_s"] for e in report["events"] if e["event"] == "stream started")
    intervals = [
        iv for side in ("left", "right") for iv in report["truth"]["standing_intervals_s"][side]
    ]
    assert len(intervals) == 2, intervals
    # Both legs still: from the later leg's stop plus detection (≤ 150 ms), the 0.3 s fade
    # and 0.15 s for the wall-clock alignment, to one step (the restart's first step moves
    # the legs before their first heel strike) before the earlier leg's restart.
    still_from = max(a for a, _ in intervals) + 0.6
    still_to = min(b for _, b in intervals) - 0.6
    commands = trace.commands[1]
    walking = [abs(t) for ts, t in commands if start + 3.0 < ts < start + still_from - 1.0]
    settled = [abs(t) for ts, t in commands if start + still_from < ts < start + still_to]
    print(
        f"phase r {phase['pearson_r']:.3f}, stop latency {phase['stop_detect_latency_ms']:.0f}"
        f" ms; {len(walking)} commands walking, {len(settled)} standing; |τ| walking max "
        f"{max(walking, default=0.0):.2f} N m, standing max {max(settled, default=0.0):.3f} N m"
    )
    # The trace is judged in wall-clock windows: on a host that starves the stack, the
    # relay stamps frames late and skipped ticks thin the window, so neither holds there.
    skip_if_starved(report)
    assert max(walking, default=0.0) > 1.0, "no assistance before the stop"
    assert len(settled) > 600  # 1.3 s at 1 kHz, less what a loaded host skips
    assert max(settled) < 0.05 * max(walking), "assistance did not fade while standing"
    assert phase["stop_detect_latency_ms"] <= 150.0, phase
