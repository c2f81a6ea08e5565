"""Real-time scheduling, niceness and CPU pinning of a process's threads."""

from __future__ import annotations

import logging
import os
from pathlib import Path

log = logging.getLogger("exo.launcher")


def pin_threads(pid: int, cpus: tuple[int, ...]) -> bool:
    """Restrict every thread of ``pid`` to ``cpus``; threads started later inherit it."""
    try:
        for tid in threads(pid):
            os.sched_setaffinity(tid, cpus)
        return True
    except (OSError, AttributeError):
        return False


def threads(pid: int) -> list[int]:
    try:
        return [int(tid) for tid in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return [pid]


# Zenoh's runtime threads (tokio workers): rx-N, tx-N, acc-N, net-N, app-N.
ZENOH_IO_THREADS = ("rx-", "tx-", "acc-", "net-", "app-")


def thread_name(pid: int, tid: int) -> str:
    try:
        return Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
    except OSError:
        return ""


def request_realtime(pid: int, priority: int, only_prefixes: tuple[str, ...] | None = None) -> str:
    """Ask for SCHED_FIFO; return what the process got ("fifo", "nice" or "normal").

    Linux schedules threads, not processes: every existing thread (Zenoh's, the CAN
    reader's) is raised too, or the loop would wait on threads it outranks. With
    ``only_prefixes``, only the threads whose names start so are raised.
    """
    try:
        for tid in threads(pid):
            if only_prefixes is None or thread_name(pid, tid).startswith(only_prefixes):
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        return "fifo"
    except (PermissionError, OSError, AttributeError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, pid, -5)
        return "nice"
    except (PermissionError, OSError):
        return "normal"


def renice(
    pid: int, nice: int, only_prefixes: tuple[str, ...], also: tuple[int | None, ...] = ()
) -> str:
    """Threads of ``pid`` named ``only_prefixes…``, and the ``also`` thread ids, at
    ``nice`` (Linux keeps a nice value per thread; others in the process, such as an
    embedding program's worker pools, keep theirs)."""
    try:
        for tid in threads(pid):
            if tid in also or thread_name(pid, tid).startswith(only_prefixes):
                os.setpriority(os.PRIO_PROCESS, tid, nice)
    except (PermissionError, OSError) as exc:
        log.warning("could not renice process %d to %d: %s", pid, nice, exc)
        return "normal"
    return f"nice {nice}"


def lower_priority(tid: int, priority: int) -> None:
    """Move one consumer thread below its process's I/O threads."""
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:  # the thread may have ended
        log.debug("could not reset scheduling of %d: %s", tid, exc)
