"""The host stall witness: its steal reading, its event matching and a short real run."""

import json
import os
import subprocess
import sys
import time

from deploy.bench.soak import _attribute
from deploy.launch.host_witness import cpu_steal_ticks, matching_events

PROC_STAT = """cpu  10 0 5 100 0 0 1 7 0 0
cpu0 5 0 2 50 0 0 1 3 0 0
cpu1 5 0 3 50 0 0 0 4 0 0
intr 1 2 3
"""


def test_steal_is_the_eighth_value_of_the_cpus_line():
    assert cpu_steal_ticks(0, PROC_STAT) == 3
    assert cpu_steal_ticks(1, PROC_STAT) == 4
    assert cpu_steal_ticks(7, PROC_STAT) is None


def _witness(*events_per_cpu):
    return {"cpus": [{"cpu": i, "events": events} for i, events in enumerate(events_per_cpu)]}


def test_an_event_covers_its_wake_up_and_the_lateness_after_it():
    stall = {"wall_s": 100.0, "late_ms": 20.0, "after_s": 5.0, "steal_ms": 0.0}
    witness = _witness([stall], [])
    assert matching_events(witness, 100.015, window_s=0.0) == [{"cpu": 0, **stall}]
    assert matching_events(witness, 100.05, window_s=0.0) == []
    assert matching_events(witness, 99.96, window_s=0.05) == [{"cpu": 0, **stall}]


def test_the_verdict_blames_the_host_only_when_a_witness_stopped_too():
    def report(lateness_ms, at):
        return {
            "timing": {"torque_loop": {"max_lateness_ms": lateness_ms, "max_lateness_wall_s": at}}
        }

    witness = _witness([{"wall_s": 50.0, "late_ms": 9.0, "after_s": 1.0, "steal_ms": 0.0}])
    assert _attribute(report(11.8, 50.004), witness)["verdict"] == "host"
    assert _attribute(report(30.0, 50.004), witness)["verdict"] == "stack"
    assert _attribute(report(12.0, 80.0), witness)["verdict"] == "stack"
    assert _attribute(report(1.2, 80.0), witness)["verdict"] == "none"
    assert _attribute(report(12.0, None), witness)["verdict"] == "unknown"


def test_a_short_watch_counts_every_period():
    # In a child: the watch pins its thread and raises it to SCHED_FIFO.
    cpu = sorted(os.sched_getaffinity(0))[0]
    code = (
        f"import json; from deploy.launch.host_witness import watch_cpu; "
        f"print(json.dumps(watch_cpu({cpu}, 0.3, 0.01, 0.5, priority=40)))"
    )
    result = json.loads(
        subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=30
        ).stdout
    )
    assert 25 <= result["wakes"] <= 30
    assert result["worst_lateness_ms"] >= 0.0
    assert result["scheduling"] in ("fifo 40", "normal")


def test_the_command_stops_on_sigint_and_still_writes_its_figures(tmp_path):
    out = tmp_path / "w.json"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.launch.host_witness",
            "--duration",
            "60",
            "--out",
            str(out),
            "--period-ms",
            "5",
        ]
    )
    try:
        time.sleep(1.0)
        proc.send_signal(2)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    cpus = json.loads(out.read_text())["cpus"]
    assert [c["cpu"] for c in cpus] == sorted(os.sched_getaffinity(0))
    assert all(c["wakes"] > 50 for c in cpus)
