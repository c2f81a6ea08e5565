"""End to end: a recorder stopped for 5 s mid-walk (SIGSTOP, both legs) holds up nothing.

Before the publishers dropped for a stalled reader (congestion control BLOCK), this
very stop froze the IMU source and the torque loop once the socket buffers filled: worst
lateness 469 ms and 21 assistance drop-outs on stale phase (docs/performance.md). Now the
stopped recorder is the only one to lose, and what it loses is a counted gap.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.recording.validate import validate
from tests.conftest import unique_can_channel
from tests.e2e.test_exo_up import host_starved, outside_load

pytestmark = pytest.mark.e2e

EXO = [sys.executable, "-m", "deploy.cli"]
PAUSE_AT_S, PAUSE_S = 7.0, 5.0
SCENARIO = f"""\
name: observer-stall
description: Walk at 1.0 m/s while the recorder is stopped (SIGSTOP) for {PAUSE_S} s.
duration_s: 20
seed: 0
gait: {{speed_mps: 1.0}}
events:
  - {{t: {PAUSE_AT_S}, action: pause, service: recorder, duration_s: {PAUSE_S}}}
"""
DATA_TOPICS = (
    "exo/exo1/imu",
    "exo/exo1/left/phase",
    "exo/exo1/right/phase",
    "exo/exo1/left/torque/state",
    "exo/exo1/right/torque/state",
    "exo/exo1/sim/truth/left",
    "exo/exo1/sim/truth/right",
)
# A loop held up by its observer waits for the observer: BLOCK gave 469 ms.
HELD_UP_MS = 100.0


@pytest.fixture(scope="module")
def stalled_recorder_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("observer-stall")
    scenario = tmp / "observer-stall.yaml"
    scenario.write_text(SCENARIO)
    report_path, mcap = tmp / "report.json", tmp / "walk.mcap"
    result = subprocess.run(
        [
            *EXO,
            "up",
            "--scenario",
            str(scenario),
            "--record",
            str(mcap),
            "--report",
            str(report_path),
            "--run-dir",
            str(tmp / "run"),
            "--set",
            f"can.channel={unique_can_channel()}",
        ],
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )
    assert report_path.exists(), result.stdout + result.stderr
    return json.loads(report_path.read_text()), mcap, result.stdout + result.stderr


def test_the_recorder_was_stopped_and_resumed(stalled_recorder_run):
    report, _, output = stalled_recorder_run
    assert report["aborted"] is None, output
    events = [(e["event"], e["service"]) for e in report["events"]]
    assert ("paused by scenario", "recorder") in events
    assert ("resumed", "recorder") in events
    paused = next(e for e in report["events"] if e["event"] == "paused by scenario")
    resumed = next(e for e in report["events"] if e["event"] == "resumed")
    assert resumed["t_wall_s"] - paused["t_wall_s"] >= PAUSE_S - 0.1


def test_the_torque_loop_is_not_held_up_by_the_stopped_recorder(stalled_recorder_run):
    report, _, _ = stalled_recorder_run
    if host_starved(report):
        pytest.skip(f"host starved by load from outside the stack: {outside_load(report)}")
    loop = report["timing"]["torque_loop"]
    assert loop["max_lateness_ms"] < HELD_UP_MS, (loop, outside_load(report))
    assert report["can"]["timeouts"] <= 2, (report["can"], outside_load(report))


# From the IMU source closing its session to the launcher seeing the process gone.
SOURCE_CLOSING_S = 0.5


def _drop_outs(report: dict) -> list[dict]:
    """ASSIST → STANDBY transitions during the walk.

    The stream's end drops both legs: "phase source gone" as the IMU source closes its
    session, a few ms before the launcher sees it exit ("stream finished"). The legs
    are disabled only after phase has stopped too, however long that takes on a loaded
    machine, so the walk is judged up to the stream's end on the wall clock both stamp.
    """
    finished = [
        e["t_wall_s"]
        for e in report["events"]
        if e["service"] == "imu_bridge" and e["event"] == "stream finished"
    ]
    assert finished, report["events"]
    return [
        e
        for e in report["torque"]["safety_events"]
        if e["from_state"] == "ASSIST"
        and e["to_state"] == "STANDBY"
        and e["t_wall_s"] < finished[0] - SOURCE_CLOSING_S
    ]


# Tracking bound of this 20-s run: the paper's best figure. The host's rare stall (one
# of 10-125 ms per 5-10 min of running: this VM's kernel does not preempt itself, and
# its hypervisor takes the CPUs now and then; docs/performance.md, round 5) can take
# one leg of a 20-s run to 2.4 % wherever it falls; the 2.0 %
# goal is judged on the 60-s runs there. What this test pins on the stopped recorder
# is the stall window below.
TRACKING_BOUND_PCT = 3.0
# Stopping the recorder has cost one torque tick up to 10.9 ms (0.12 s after SIGSTOP,
# one run of four): over the 10 ms, not explained yet (docs/performance.md,
# change 15). A recorder that held the chain up took 469 ms; this bound catches that.
OWN_STALL_MS = 50.0


def test_assistance_holds_while_the_recorder_stops_and_resumes(stalled_recorder_run):
    report, _, _ = stalled_recorder_run
    if host_starved(report):
        pytest.skip(f"host starved by load from outside the stack: {outside_load(report)}")
    assert not _drop_outs(report), outside_load(report)
    for side, leg in report["torque"]["per_side"].items():
        assert leg["rms_error_pct_of_peak"] <= TRACKING_BOUND_PCT, (side, leg, outside_load(report))
    # A loop late by more than a few ms while the recorder was stopped, or in the second
    # after it resumed, is the recorder's doing.
    loop = report["timing"]["torque_loop"]
    events = {e["event"]: e["t_wall_s"] for e in report["events"] if e["service"] == "recorder"}
    worst_at = loop["max_lateness_wall_s"]  # None: the loop was never late at all
    in_window = worst_at is not None and (
        events["paused by scenario"] <= worst_at <= events["resumed"] + 1.0
    )
    assert not (in_window and loop["max_lateness_ms"] > OWN_STALL_MS), (loop, events)


def test_what_the_recorder_missed_is_counted_never_silent(stalled_recorder_run):
    report, mcap, _ = stalled_recorder_run
    check = validate(Path(mcap))
    # Gaps are what a stopped reader may lose; they are counted, not a broken file.
    assert [p for p in check["problems"] if "sequence gaps" not in p] == [], check["problems"]
    published = report["messages"]["published"]
    for key in DATA_TOPICS:
        topic = check["topics"][key]
        # Every sequence number from the first recorded to the last published is
        # either in the file or a counted gap: nothing vanished unseen, not even at
        # the end (the recorder, resumed, caught up before it was stopped).
        assert topic["last_seq"] == published[key], (key, topic, published[key])
        assert topic["messages"] + topic["gaps"] == topic["last_seq"] - topic["first_seq"] + 1
    assert report["recording"]["sequence_gaps"] == sum(
        check["topics"][key]["gaps"] for key in check["topics"]
    )
