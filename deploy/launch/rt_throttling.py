"""The kernel's real-time throttling, read for every report and lifted on request.

Why: Linux lets SCHED_FIFO threads use at most ``sched_rt_runtime_us`` of every
``sched_rt_period_us`` (950 ms of 1 s by default) and then stops them all so that
normal tasks can run. On a host whose cores the real-time chain nearly fills (two
vCPUs), the limit is reached and every real-time thread of the stack freezes at once
for up to 50 ms (docs/torque.md, "Host setup", has the measurements).
``exo up --rt-throttling off`` writes -1 for the run and puts the previous value back
when the stack is down; it needs root, never happens by default, and the report
records what the run had.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

log = logging.getLogger("exo.launcher")

RUNTIME_PATH = Path("/proc/sys/kernel/sched_rt_runtime_us")
PERIOD_PATH = Path("/proc/sys/kernel/sched_rt_period_us")
UNLIMITED = -1


class RtThrottlingMode(StrEnum):
    """``--rt-throttling``: leave the host's limit as it is, or lift it for the run."""

    KEEP = "keep"
    OFF = "off"


def _read_int(path: Path) -> int | None:
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


@dataclass
class RtThrottling:
    """Reads, and optionally lifts for one run, the real-time runtime limit."""

    runtime_path: Path = RUNTIME_PATH
    period_path: Path = PERIOD_PATH
    _restore_to: int | None = None
    lift_error: str | None = None

    def snapshot(self) -> dict[str, object]:
        runtime = _read_int(self.runtime_path)
        return {
            "runtime_us": runtime,
            "period_us": _read_int(self.period_path),
            "enabled": None if runtime is None else runtime != UNLIMITED,
            "lifted_for_run": self._restore_to is not None,
            "lift_error": self.lift_error,
        }

    def lift(self) -> bool:
        """Set the runtime to unlimited until :meth:`restore`; False (and why, in
        ``lift_error``) when the host does not allow it."""
        current = _read_int(self.runtime_path)
        if current is None:
            self.lift_error = f"cannot read {self.runtime_path}"
        elif current == UNLIMITED:
            return True
        else:
            try:
                self.runtime_path.write_text(f"{UNLIMITED}\n")
            except OSError as exc:
                self.lift_error = f"cannot write {self.runtime_path}: {exc.strerror or exc}"
            else:
                self._restore_to = current
                log.warning(
                    "real-time throttling lifted for this run (%s was %d)",
                    self.runtime_path,
                    current,
                )
                return True
        log.warning("--rt-throttling off: %s; the run keeps the kernel's limit", self.lift_error)
        return False

    def restore(self) -> None:
        if self._restore_to is None:
            return
        try:
            self.runtime_path.write_text(f"{self._restore_to}\n")
        except OSError as exc:
            log.error("could not restore %s to %d: %s", self.runtime_path, self._restore_to, exc)
            return
        log.info("real-time throttling restored (%s = %d)", self.runtime_path, self._restore_to)
        self._restore_to = None
