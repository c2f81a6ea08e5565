"""How busy the host was with work that is not the stack's, from /proc.

A real-time test may blame the machine only for load it can show came from outside
the stack: CPU time of other processes and time the hypervisor took away (steal). The
launcher puts both in the report's ``timing.host``.

Other processes' CPU is summed per process (``/proc/PID/stat``: user, system and reaped
children's time of every user-space process outside the launcher's tree), the same
accounting as the stack's own per-process figures. The machine-wide busy time of
``/proc/stat`` less the stack's CPU, used before, is not comparable on this project's
VM: over one run it read from 0.2 to 1.9 cores while the stack alone used about 1, so it
blamed outside load that did not exist and hid load that did. It stays in the report
as ``host_busy_cores``, for information. Kernel threads are left out: they do the
stack's own network and timer work as well as anyone's.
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


_PF_KTHREAD = 0x00200000

# pid → (start time in clock ticks, CPU seconds so far incl. reaped children, parent pid)
ProcessTimes = dict[int, tuple[int, float, int]]


def parse_process_stat(text: str, ticks_per_s: float) -> tuple[int, float, int, bool] | None:
    """(start time, CPU s incl. reaped children, parent pid, kernel thread?) of one
    ``/proc/PID/stat`` line; None if it cannot be read."""
    try:
        fields = text.rsplit(")", 1)[1].split()
        ppid, flags = int(fields[1]), int(fields[6])
        utime, stime, cutime, cstime = (int(v) for v in fields[11:15])
        start = int(fields[19])
    except (IndexError, ValueError):
        return None
    return start, (utime + stime + cutime + cstime) / ticks_per_s, ppid, bool(flags & _PF_KTHREAD)


def read_process_times() -> ProcessTimes:
    """Every user-space process's CPU so far (kernel threads left out)."""
    ticks = os.sysconf("SC_CLK_TCK")
    out: ProcessTimes = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            parsed = parse_process_stat((entry / "stat").read_text(), ticks)
        except OSError:
            continue  # gone meanwhile
        if parsed is not None and not parsed[3]:
            out[int(entry.name)] = parsed[:3]
    return out


def outside_cpu_s(before: ProcessTimes, after: ProcessTimes, stack_root: int) -> float:
    """CPU seconds that processes outside ``stack_root``'s tree used between the two
    snapshots (a process that started meanwhile counts whole)."""
    parents = {pid: times[2] for pid, times in after.items()}

    def in_stack(pid: int) -> bool:
        seen = 0
        while pid > 1 and seen < 64:
            if pid == stack_root:
                return True
            pid = parents.get(pid, 0)
            seen += 1
        return False

    total = 0.0
    for pid, (start, cpu_s, _) in after.items():
        if in_stack(pid):
            continue
        earlier = before.get(pid)
        total += cpu_s - earlier[1] if earlier is not None and earlier[0] == start else cpu_s
    return max(0.0, total)


def foreign_load(
    before: CpuTimes | None,
    after: CpuTimes | None,
    stack_cpu_s: float | None,
    wall_s: float,
    outside_s: float | None = None,
) -> dict[str, float | None]:
    """CPU cores used by processes that are not the stack's (``outside_s`` over the
    run, from :func:`outside_cpu_s`), the steal share (%), and the machine's busy cores
    (``/proc/stat``, for information only)."""
    if before is None or after is None or wall_s <= 0:
        return {"foreign_cpu_cores": None, "steal_pct": None, "host_busy_cores": None}
    busy = after.busy_s - before.busy_s
    total = after.total_s - before.total_s
    steal_pct = 100.0 * (after.steal_s - before.steal_s) / total if total > 0 else None
    foreign = None if stack_cpu_s is None or outside_s is None else outside_s / wall_s
    return {"foreign_cpu_cores": foreign, "steal_pct": steal_pct, "host_busy_cores": busy / wall_s}
