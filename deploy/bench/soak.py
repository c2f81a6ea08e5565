"""Soak benchmark: a long full-stack ``exo up --record`` run, then the recording checked.

    python -m deploy.bench.soak --duration 600 --out runs/soak

runs ``walk-1.0`` with both legs (IMU frames at 200 Hz, torque 1 kHz per leg, CAN
command/reply/sensor frames) for ``--duration`` seconds with the recorder, and writes
``soak.json``: the recorder's own figures (messages, sequence gaps, bytes, write rate, how far it
lagged), ``exo check``'s validation of the file, and the host-timing section of
the report (a shared VM's CPU steal shows there).

Beside the stack runs the host stall witness (``deploy.launch.host_witness``): one idle
real-time sleeper per CPU, above every stage. ``stall_attribution`` lines the torque
loop's worst lateness up with what the witnesses saw at that moment: a witness as late
as the loop means the host (hypervisor or kernel) stopped that CPU, none means the
stack stalled itself.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from deploy.bench.output import emit
from deploy.launch.host_witness import WitnessRun, matching_events
from deploy.launch.rt_throttling import RtThrottlingMode
from deploy.recording.trace import trace
from deploy.recording.validate import validate


def run(
    duration_s: float, out: Path, scenario: str = "walk-1.0", rt_throttling: str = "keep"
) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    mcap = out / "soak.mcap"
    report_path = out / "report.json"
    started = time.monotonic()
    # The witnesses outlive the run (start-up and teardown included) and stop with it.
    witness = WitnessRun(duration_s + 600, out / "witness.json")
    try:
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "deploy.cli",
                "up",
                "--scenario",
                scenario,
                "--duration",
                str(duration_s),
                "--record",
                str(mcap),
                "--report",
                str(report_path),
                "--run-dir",
                str(out / "run"),
                "--set",
                f"can.channel=soak-{os.getpid()}",
                "--rt-throttling",
                rt_throttling,
            ],
            capture_output=True,
            text=True,
            check=False,
            timeout=duration_s + 600,
        )
    finally:
        witness.stop()
    witnessed = witness.result()
    wall = time.monotonic() - started
    report = json.loads(report_path.read_text())
    check = validate(mcap)
    hops = trace(mcap)["hops_ms"]
    recording = report.get("recording") or {}
    result = {
        "duration_s": duration_s,
        "scenario": scenario,
        "exo_up_exit_code": proc.returncode,
        "wall_s": wall,
        "aborted": report.get("aborted"),
        "recording": {k: v for k, v in recording.items() if k != "messages_per_topic"},
        "messages_per_topic": recording.get("messages_per_topic"),
        "check": {k: v for k, v in check.items() if k != "topics"},
        "recorder_lag_ms": hops["imu_publish_to_recorder"],
        "latency_ms": report.get("latency_ms"),
        "timing": report.get("timing"),
        "services_cpu_s": {name: s.get("cpu_s") for name, s in report["services"].items()},
        "messages_dropped": report["messages"]["dropped"],
        "host_witness": _witness_summary(witnessed),
        "stall_attribution": _attribute(report, witnessed),
    }
    (out / "soak.json").write_text(json.dumps(result, indent=2))
    return result


def _witness_summary(witnessed: dict[str, Any]) -> dict[str, Any]:
    if "error" in witnessed:
        return witnessed
    return {
        f"cpu{c['cpu']}": {
            k: c[k] for k in ("scheduling", "wakes", "late_wakes", "worst_lateness_ms")
        }
        | {"events": c["events"][:50]}
        for c in witnessed["cpus"]
    }


def _attribute(report: dict[str, Any], witnessed: dict[str, Any]) -> dict[str, Any]:
    """What the witnesses saw when the torque loop was at its latest."""
    loop = (report.get("timing") or {}).get("torque_loop") or {}
    wall_s = loop.get("max_lateness_wall_s")
    lateness_ms = loop.get("max_lateness_ms")
    if wall_s is None or "error" in witnessed:
        return {"torque_worst_lateness_ms": lateness_ms, "verdict": "unknown"}
    seen = matching_events(witnessed, wall_s)
    host_ms = max((e["late_ms"] for e in seen), default=0.0)
    # The loop's wake-up is a stall of at least its lateness; a witness that lost at
    # least half as much at that moment stopped with it.
    verdict = (
        "host"
        if lateness_ms and host_ms >= 0.5 * lateness_ms
        else "stack"
        if lateness_ms and lateness_ms > 5.0
        else "none"
    )
    return {
        "torque_worst_lateness_ms": lateness_ms,
        "at_wall_s": wall_s,
        "witness_events": seen,
        "witness_worst_then_ms": host_ms,
        "verdict": verdict,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--out", type=Path, default=Path("runs/soak"))
    parser.add_argument("--scenario", default="walk-1.0")
    parser.add_argument(
        "--rt-throttling",
        choices=[m.value for m in RtThrottlingMode],
        default=RtThrottlingMode.KEEP.value,
        help="as exo up --rt-throttling (docs/torque.md, 'Host setup')",
    )
    parser.add_argument(
        "--json", action="store_true", help="print the JSON instead of the table of figures"
    )
    args = parser.parse_args()
    result = run(args.duration, args.out, args.scenario, args.rt_throttling)
    summary = {
        k: result[k]
        for k in ("exo_up_exit_code", "recording", "check", "messages_dropped", "stall_attribution")
    }
    # soak.json (written by run) is the whole result; this is its summary.
    emit(summary, title=f"recording soak, {args.duration:.0f} s", as_json=args.json)


if __name__ == "__main__":
    main()
