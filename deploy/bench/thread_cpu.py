"""CPU per process and per thread of a running stack, over a window, from /proc.

    python -m deploy.bench.thread_cpu --seconds 15 [--threads 25]

Run it while ``exo up`` streams. It samples every thread's utime + stime twice and
prints the difference as a percentage of one core: per service (``exo run NAME``,
the launcher with its monitor, the recorder) and per thread (``python`` is the main
thread and Python's own threads; ``rx-N``/``tx-N``/``acc-N``/``net-N``/``app-N`` are
Zenoh's). It reads /proc only, so it costs the stack nothing while it waits. This is
how docs/performance.md split the stack's CPU; a profiler shows what inside a thread.
"""

from __future__ import annotations

import argparse
import os
import time
from collections import Counter
from pathlib import Path


def process_name(cmdline: list[str]) -> str | None:
    """The stack's name for a process, or None for a process that is not the stack's."""
    if "deploy.cli" not in " ".join(cmdline) and not any(a.endswith("/exo") for a in cmdline):
        return None
    if "run" in cmdline:
        index = cmdline.index("run")
        return cmdline[index + 1] if index + 1 < len(cmdline) else "run"
    if "record" in cmdline:
        return "recorder"
    if "up" in cmdline:
        return "launcher"
    return None


def thread_times() -> dict[tuple[str, str], int]:
    """(process name, thread name:tid) → CPU clock ticks so far, for the stack's threads."""
    ticks: dict[tuple[str, str], int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().decode(errors="replace").split("\0")
            tids = [t.name for t in (entry / "task").iterdir()]
        except OSError:
            continue
        name = process_name([part for part in cmdline if part])
        if name is None:
            continue
        for tid in tids:
            try:
                stat = (entry / "task" / tid / "stat").read_text()
            except OSError:
                continue
            comm = stat[stat.index("(") + 1 : stat.rindex(")")]
            fields = stat[stat.rindex(")") + 2 :].split()
            ticks[(name, f"{comm}:{tid}")] = int(fields[11]) + int(fields[12])
    return ticks


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=15.0, help="sampling window")
    parser.add_argument("--threads", type=int, default=25, help="threads to list")
    args = parser.parse_args(argv)
    if not 0 < args.seconds <= 600:
        parser.error("--seconds must be in (0, 600]")
    hz = os.sysconf("SC_CLK_TCK")
    before = thread_times()
    started = time.monotonic()
    time.sleep(args.seconds)
    after = thread_times()
    elapsed = time.monotonic() - started
    per_thread: Counter[tuple[str, str]] = Counter()
    per_process: Counter[str] = Counter()
    for key, value in after.items():
        share = (value - before.get(key, 0)) / hz / elapsed
        per_thread[key] += share
        per_process[key[0]] += share
    if not per_process:
        print("no process of the stack is running")
        return 1
    print(f"CPU over {elapsed:.1f} s, % of one core")
    for name, share in per_process.most_common():
        print(f"  {name:12s} {100 * share:6.1f}")
    print(f"  {'total':12s} {100 * sum(per_process.values()):6.1f}")
    print("busiest threads")
    for (name, thread), share in per_thread.most_common(args.threads):
        print(f"  {name:12s} {thread:22s} {100 * share:6.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
