"""How busy the host was with work that is not the stack's, from /proc/stat.

A real-time test may blame the machine only for load it can show came from outside
the stack: CPU time of other processes (the host's busy time less the stack's own
CPU, which the launcher measures per process) and time the hypervisor took away
(steal). The launcher puts both in the report's ``timing.host``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class CpuTimes:
    """Machine-wide CPU seconds so far (all CPUs together)."""

    busy_s: float
    steal_s: float
    total_s: float


def parse_proc_stat(text: str, ticks_per_s: float) -> CpuTimes:
    """The aggregate ``cpu`` line of /proc/stat: user nice system idle iowait irq
    softirq steal (guest time is already inside user)."""
    for line in text.splitlines():
        fields = line.split()
        if fields and fields[0] == "cpu":
            values = [int(v) for v in fields[1:9]] + [0] * max(0, 9 - len(fields))
            user, nice, system, idle, iowait, irq, softirq, steal = values[:8]
            busy = user + nice + system + irq + softirq
            total = busy + idle + iowait + steal
            return CpuTimes(busy / ticks_per_s, steal / ticks_per_s, total / ticks_per_s)
    raise ValueError("no aggregate cpu line in /proc/stat")


def read_cpu_times() -> CpuTimes | None:
    try:
        return parse_proc_stat(Path("/proc/stat").read_text(), os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError):
        return None


def foreign_load(before: CpuTimes | None, after: CpuTimes | None, stack_cpu_s: float | None,
                 wall_s: float) -> dict[str, float | None]:
    """CPU cores used by processes that are not the stack's, and the steal share (%)."""
    if before is None or after is None or wall_s <= 0:
        return {"foreign_cpu_cores": None, "steal_pct": None, "host_busy_cores": None}
    busy = after.busy_s - before.busy_s
    total = after.total_s - before.total_s
    steal_pct = 100.0 * (after.steal_s - before.steal_s) / total if total > 0 else None
    foreign = None if stack_cpu_s is None else max(0.0, busy - stack_cpu_s) / wall_s
    return {"foreign_cpu_cores": foreign, "steal_pct": steal_pct,
            "host_busy_cores": busy / wall_s}
