"""Host stall witness: is a late real-time loop the stack's doing or the host's?

    python -m deploy.launch.host_witness --duration 600 --out witness.json

One process per CPU, pinned to it, runs SCHED_FIFO above every stage of the chain
(topology.yaml's levels top out at 30, the launcher's supervising thread at 31) and
does nothing but sleep to the next period boundary. It records each wake-up later
than ``--threshold-ms``, with that CPU's steal time (/proc/stat) over the window. It
needs almost no CPU, so a late wake-up here means that nothing at that priority could
run on that CPU: either the hypervisor held the virtual CPU (its steal grows) or the
kernel itself ran with preemption off (steal flat). When the torque loop's worst
lateness lines up with a witness event, the stall was the host's; when no witness saw
anything, it was the stack's (or its priorities'). ``deploy.bench.soak``
runs it beside every soak.

Steal is counted in clock ticks (10 ms at the usual USER_HZ of 100): a short host
pause may show as one tick or none, so steal is evidence when it moves, not proof
when it does not.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

WITNESS_PRIORITY = 40
MAX_EVENTS = 1000
STEAL_SAMPLE_S = 0.1


def cpu_steal_ticks(cpu: int, text: str | None = None) -> int | None:
    """The steal column (the 8th value) of /proc/stat's ``cpuN`` line."""
    try:
        text = Path("/proc/stat").read_text() if text is None else text
    except OSError:
        return None
    tag = f"cpu{cpu}"
    for line in text.splitlines():
        fields = line.split()
        if fields and fields[0] == tag and len(fields) > 8:
            return int(fields[8])
    return None


def watch_cpu(
    cpu: int,
    duration_s: float,
    period_s: float,
    threshold_s: float,
    priority: int,
    stopped: list[bool] | None = None,
) -> dict[str, Any]:
    """Run on ``cpu`` for ``duration_s`` (or until ``stopped[0]`` is set); returns the
    figures and the late wake-ups."""
    stopped = [False] if stopped is None else stopped
    os.sched_setaffinity(0, {cpu})
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        scheduling = f"fifo {priority}"
    except (PermissionError, OSError):
        scheduling = "normal"
    tick_s = 1.0 / os.sysconf("SC_CLK_TCK")
    events: list[dict[str, float]] = []
    lateness_sum = 0.0
    worst = 0.0
    wakes = 0
    late = 0
    start = time.monotonic()
    wall_offset = time.time() - start
    steal_at = (start, cpu_steal_ticks(cpu))
    next_wake = start + period_s
    end = start + duration_s
    while next_wake < end and not stopped[0]:
        delay = next_wake - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        now = time.monotonic()
        lateness = now - next_wake
        wakes += 1
        lateness_sum += lateness
        worst = max(worst, lateness)
        if lateness > threshold_s:
            late += 1
            steal = cpu_steal_ticks(cpu)
            if len(events) < MAX_EVENTS:
                before_t, before_steal = steal_at
                events.append(
                    {
                        "wall_s": round(next_wake + wall_offset, 4),
                        "after_s": round(next_wake - start, 4),
                        "late_ms": round(lateness * 1e3, 3),
                        # Steal over the window since the last sample (≤ 0.1 s + the stall).
                        "steal_ms": (
                            None
                            if steal is None or before_steal is None
                            else round((steal - before_steal) * tick_s * 1e3, 1)
                        ),
                        "steal_window_ms": round((now - before_t) * 1e3, 1),
                    }
                )
            steal_at = (now, steal)
        elif now - steal_at[0] >= STEAL_SAMPLE_S:
            steal_at = (now, cpu_steal_ticks(cpu))
        # Skip the boundaries a stall swallowed rather than waking for each of them.
        next_wake += period_s * max(1, int((now - next_wake) / period_s) + 1)
    return {
        "cpu": cpu,
        "scheduling": scheduling,
        "period_ms": period_s * 1e3,
        "threshold_ms": threshold_s * 1e3,
        "wakes": wakes,
        "late_wakes": late,
        "mean_lateness_ms": lateness_sum / wakes * 1e3 if wakes else None,
        "worst_lateness_ms": worst * 1e3,
        "events": events,
    }


def matching_events(
    witness: dict[str, Any], wall_s: float, window_s: float = 0.05
) -> list[dict[str, float]]:
    """Witness events (any CPU) whose late wake-up overlaps ``wall_s`` ± ``window_s``:
    an event at wall time w that was l late covers [w, w + l]."""
    found = []
    for cpu in witness.get("cpus", []):
        for event in cpu.get("events", []):
            begin = event["wall_s"]
            finish = begin + event["late_ms"] / 1e3
            if begin - window_s <= wall_s <= finish + window_s:
                found.append({"cpu": cpu["cpu"], **event})
    return found


class WitnessRun:
    """The witnesses as child processes (one per CPU) for a bounded run."""

    def __init__(
        self, duration_s: float, out: Path, period_ms: float = 2.0, threshold_ms: float = 3.0
    ) -> None:
        self.out = out
        self._proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "deploy.launch.host_witness",
                "--duration",
                str(duration_s),
                "--out",
                str(out),
                "--period-ms",
                str(period_ms),
                "--threshold-ms",
                str(threshold_ms),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )

    def result(self, timeout_s: float = 30.0) -> dict[str, Any]:
        try:
            _, err = self._proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            _, err = self._proc.communicate()
            return {"error": "the witness did not stop in time"}
        if self._proc.returncode != 0 or not self.out.exists():
            return {"error": f"the witness failed ({self._proc.returncode}): {err.strip()}"}
        return json.loads(self.out.read_text())

    def stop(self) -> None:
        if self._proc.poll() is None:
            self._proc.send_signal(signal.SIGINT)


def _child(cpu: int, args: argparse.Namespace, out: Path) -> int:
    pid = os.fork()
    if pid == 0:
        stopped = [False]
        signal.signal(signal.SIGINT, lambda *_: stopped.__setitem__(0, True))
        signal.signal(signal.SIGTERM, lambda *_: stopped.__setitem__(0, True))
        code = 1
        try:
            result = watch_cpu(
                cpu,
                args.duration,
                args.period_ms / 1e3,
                args.threshold_ms / 1e3,
                args.priority,
                stopped,
            )
            out.write_text(json.dumps(result))
            code = 0
        finally:
            os._exit(code)
    return pid


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--duration",
        type=float,
        required=True,
        help="seconds to watch (the witness always stops by itself)",
    )
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--period-ms", type=float, default=2.0)
    parser.add_argument("--threshold-ms", type=float, default=3.0)
    parser.add_argument("--priority", type=int, default=WITNESS_PRIORITY)
    args = parser.parse_args(argv)
    if not (0 < args.duration <= 24 * 3600):
        parser.error("--duration must be in (0, 86400] s")
    if not (0.5 <= args.period_ms <= 100):
        parser.error("--period-ms must be in [0.5, 100]")
    cpus = sorted(os.sched_getaffinity(0))
    parts = {cpu: args.out.with_name(f"{args.out.name}.cpu{cpu}") for cpu in cpus}
    children = {cpu: _child(cpu, args, part) for cpu, part in parts.items()}

    def forward(signum: int, _frame: object) -> None:
        for pid in children.values():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signum)

    signal.signal(signal.SIGINT, forward)
    signal.signal(signal.SIGTERM, forward)
    for pid in children.values():
        os.waitpid(pid, 0)
    results = []
    for _cpu, part in parts.items():
        if part.exists():
            results.append(json.loads(part.read_text()))
            part.unlink()
    args.out.write_text(json.dumps({"cpus": results}, indent=1))


if __name__ == "__main__":
    main()
