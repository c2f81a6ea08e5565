"""End to end: ``exo fleet up``, two exo hosts and a station as network namespaces with a
Zenoh router between them, a cable cut and a router restart mid-walk (docs/fleet.md)."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest

from deploy.fleet.network import NETNS_DIR, PREFIX, netns_unavailable_reason
from tests.e2e.test_exo_up import ENV, EXO

pytestmark = pytest.mark.e2e

DURATION_S = 30.0
# The operator's status query runs from 1 s (it takes several seconds on this loaded
# machine); the cut and the restart come after it.
CUT_AT_S, CUT_FOR_S = 14.0, 2.0
RESTART_AT_S = 22.0
GAP_S = 0.1


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, str, Path]:
    reason = netns_unavailable_reason()
    if reason is not None:
        pytest.skip(f"network namespaces unavailable here: {reason}")
    out = tmp_path_factory.mktemp("fleet")
    result = subprocess.run(
        [
            *EXO,
            "fleet",
            "up",
            "--exos",
            "2",
            "--duration",
            str(DURATION_S),
            "--report",
            str(out),
            "--cut",
            f"exo1@{CUT_AT_S}:{CUT_FOR_S}",
            "--restart-router-at",
            str(RESTART_AT_S),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=ENV,
        check=False,
    )
    output = result.stdout + result.stderr
    assert (out / "fleet.json").exists(), output
    return json.loads((out / "fleet.json").read_text()), output, out


def test_the_fleet_runs_and_leaves_no_namespace_behind(fleet) -> None:
    report, output, out = fleet
    assert report["error"] is None, output
    for device, summary in report["devices"].items():
        assert summary["exit_codes"] and not any(summary["exit_codes"].values()), (device, output)
    leftovers = [p.name for p in NETNS_DIR.glob(f"{PREFIX}-*")] if NETNS_DIR.is_dir() else []
    assert leftovers == []
    # The test subnet never existed outside the namespaces.
    here = subprocess.run(["ip", "-o", "addr"], capture_output=True, text=True, check=True)
    assert "10.77.0." not in here.stdout
    assert (out / "station.mcap").exists()


def test_every_exo_assists_through_the_cut_and_the_restart(fleet) -> None:
    report, _, directory = fleet
    for device, summary in report["devices"].items():
        for side, tracking in summary["tracking_pct_of_peak"].items():
            assert tracking <= 2.0, (device, side, tracking)
        # Assistance is never dropped mid-walk: the only exits from ASSIST come once the
        # walk is over (the phase source gone, or its last estimate gone stale first:
        # which comes first at the end depends on how fast the bridge exits).
        exo = json.loads((directory / device / "report.json").read_text())
        start = next(e["t_wall_s"] for e in exo["events"] if e["event"] == "stream started")
        mid_walk = [
            e
            for e in exo["torque"]["safety_events"]
            if e["from_state"] == "ASSIST" and e["t_wall_s"] < start + exo["duration_s"] - 0.05
        ]
        assert not mid_walk, (device, summary["safety_events"])
        assert summary["reply_timeouts"] == 0


def test_the_cut_exo_keeps_its_assistance_on_its_own_can_trace(fleet) -> None:
    report, _, _ = fleet
    cut = report["station"]["events"]["link_cut"]
    assert cut["device"] == "exo1"
    [(motor, bus)] = cut["assistance_on_its_can_trace"].items()
    assert bus["commands_during_cut"] >= 0.95 * 1000 * CUT_FOR_S, bus
    assert bus["longest_command_gap_ms_during_cut"] < 10.0, bus
    assert 0.8 <= bus["rms_ratio"] <= 1.25, bus


def test_the_station_marks_the_gap_for_the_cut_exo_only_and_resumes(fleet) -> None:
    report, _, _ = fleet
    cut = report["station"]["events"]["link_cut"]
    silence = cut["longest_silence_s"]
    assert silence["exo1"] >= 0.9 * CUT_FOR_S, silence
    assert silence["exo2"] < GAP_S, silence
    assert cut["resumed_after_link_up_s"] is not None
    assert cut["resumed_after_link_up_s"] <= 2.0, cut


def test_the_station_resumes_after_a_router_restart(fleet) -> None:
    report, _, _ = fleet
    restart = report["station"]["events"]["router_restart"]
    for device, resumed in restart["resumed_after_restart_s"].items():
        assert resumed is not None and resumed <= 2.0, (device, restart)
    # What the station missed while its router was down is counted per device: a
    # sequence gap in its recording, never silent.
    gaps = report["station"]["check"]["sequence_gaps_by_device"]
    assert gaps["exo1"] > 0 and gaps["exo2"] > 0, gaps
    assert gaps.get("station", 0) == 0


def test_only_the_stations_operator_reaches_the_exos(fleet) -> None:
    """The operator's status query crosses the router and each exo's uplink; the
    router's rules refuse it from anyone else (tests/integration/test_fleet_access.py)."""
    report, _, _ = fleet
    [asked] = [e for e in report["events"] if e["event"] == "operator asked status"]
    assert asked["exit_code"] == 0, asked
    assert sorted(a.split()[0] for a in asked["answers"]) == ["exo1", "exo2"], asked
    assert all("ASSIST" in a for a in asked["answers"]), asked
    # The exo's own per-run operator, on its host, is not the station's: unanswered.
    [local] = [e for e in report["events"] if e["event"] == "local operator asked status"]
    assert local["exit_code"] == 1 and local["answers"] == [], local
    assert "no torque service" in local["errors"], local


def test_the_station_hears_both_exos(fleet) -> None:
    report, _, _ = fleet
    for device, link in report["station"]["links"].items():
        assert link["imu_frames_received"] >= 0.8 * 200 * DURATION_S, (device, link)
        latency = link["exo_to_station_latency_ms"]
        assert 0 < latency["p50"] <= latency["p99"], (device, latency)
        assert latency["p50"] < 20.0, (device, latency)
    # exo1's samples queued through its cut arrive late, not lost: its p99 is the cut's.
    # Outside the cut and the router's restart (and 2 s after each), both links are prompt.
    for device, link in report["station"]["links"].items():
        steady = link["exo_to_station_latency_ms_outside_faults"]
        assert steady["count"] >= 0.5 * 200 * DURATION_S, (device, steady)
        assert steady["p99"] < 50.0, (device, steady, link["exo_to_station_latency_ms"])


def _fleet_processes() -> list[int]:
    """Processes still running inside a fleet namespace (``ip netns pids``)."""
    pids = []
    for entry in NETNS_DIR.glob(f"{PREFIX}-*") if NETNS_DIR.is_dir() else []:
        listed = subprocess.run(["ip", "netns", "pids", entry.name], capture_output=True, text=True)
        pids += [int(p) for p in listed.stdout.split()]
    return pids


def test_ctrl_c_mid_walk_tears_everything_down(tmp_path: Path) -> None:
    reason = netns_unavailable_reason()
    if reason is not None:
        pytest.skip(f"network namespaces unavailable here: {reason}")
    out = tmp_path / "interrupted"
    fleet_up = subprocess.Popen(
        [*EXO, "fleet", "up", "--exos", "2", "--duration", "60", "--report", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=ENV,
    )
    try:
        walking = [out / f"exo{k}" / "run" / "logs" / "imu_bridge.log" for k in (1, 2)]
        deadline = time.monotonic() + 120
        while not all(p.exists() and "streaming " in p.read_text() for p in walking):
            assert fleet_up.poll() is None, fleet_up.communicate()[0]
            assert time.monotonic() < deadline, "the walks never started"
            time.sleep(0.2)
        assert _fleet_processes()  # the hosts are up and busy
        fleet_up.send_signal(signal.SIGINT)
        output, _ = fleet_up.communicate(timeout=120)
    finally:
        if fleet_up.poll() is None:
            fleet_up.kill()
    assert fleet_up.returncode == 130, output
    assert "every namespace removed" in output
    assert [p.name for p in NETNS_DIR.glob(f"{PREFIX}-*")] == []
    assert not (out / "secrets").exists()  # the run's keys and passwords are gone


def test_a_failing_exo_ends_the_run_with_its_reason_and_removes_the_hosts(
    tmp_path: Path,
) -> None:
    reason = netns_unavailable_reason()
    if reason is not None:
        pytest.skip(f"network namespaces unavailable here: {reason}")
    out = tmp_path / "failing"
    result = subprocess.run(
        [
            *EXO,
            "fleet",
            "up",
            "--exos",
            "2",
            "--duration",
            "10",
            "--report",
            str(out),
            "--set",
            "torque.rate_hz=-1",
        ],
        capture_output=True,
        text=True,
        timeout=180,
        env=ENV,
        check=False,
    )
    assert result.returncode == 1
    assert "never came" in result.stderr, result.stderr
    report = json.loads((out / "fleet.json").read_text())
    assert report["error"] is not None
    assert [p.name for p in NETNS_DIR.glob(f"{PREFIX}-*")] == []
