"""One supervised service process: start, stop with a deadline, its CPU time."""

from __future__ import annotations

import ctypes
import logging
import os
import resource
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import psutil

log = logging.getLogger("exo.launcher")

STOP_TIMEOUT_S = 15.0  # above a node's flush to a slow reader (exolink.node)


_PR_SET_PDEATHSIG = 1


def _hang_up_when_the_launcher_dies() -> None:
    """In the child before exec: SIGHUP when the launcher's thread that started it dies.

    A SIGKILLed launcher cleans up nothing, and each service in its own session would
    otherwise run on unsupervised; on SIGHUP a service stops at once (NodeRuntime), the
    torque service with a hard zero (docs/safety.md, the kill matrix). Linux only; where
    prctl is missing the services simply do not get the signal.
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGHUP, 0, 0, 0)
        if os.getppid() == 1:  # the launcher died before prctl took effect
            os.kill(os.getpid(), signal.SIGHUP)
    except (OSError, AttributeError):
        pass


@dataclass
class ManagedProcess:
    name: str
    argv: list[str]
    log_path: Path
    popen: subprocess.Popen[bytes] | None = None
    killed_by_scenario: bool = False
    forced: bool = False
    started_s: float = 0.0
    cpu_s: float | None = None
    wall_s: float | None = None
    scheduling: str = "normal"

    def start(self, env: dict[str, str]) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        logfile = self.log_path.open("wb")
        self.popen = subprocess.Popen(
            self.argv,
            stdout=logfile,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
            preexec_fn=_hang_up_when_the_launcher_dies,
        )
        logfile.close()
        self.started_s = time.monotonic()

    @property
    def returncode(self) -> int | None:
        if self.popen is None:
            return None
        self._reap()
        # Not popen.poll(): it would reap a child that exits just now without its usage.
        return self.popen.returncode

    def _reap(self) -> None:
        """Collect an exited child with its resource usage, so a service that ends by
        itself (imu_bridge at the end of the scenario) still reports its CPU time."""
        popen = self.popen
        if popen is None or popen.returncode is not None:
            return
        try:
            pid, status, usage = os.wait4(popen.pid, os.WNOHANG)
        except ChildProcessError:
            popen.poll()  # reaped elsewhere: let Popen settle its return code
            return
        if pid == 0:
            return
        popen.returncode = os.waitstatus_to_exitcode(status)
        self.cpu_s = usage.ru_utime + usage.ru_stime
        self.wall_s = time.monotonic() - self.started_s

    def _wait(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while self.returncode is None:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True

    def send_signal(self, signum: int) -> None:
        if self.popen is not None and self.returncode is None:
            self.popen.send_signal(signum)

    def stop(self, signum: int = signal.SIGTERM, timeout_s: float = STOP_TIMEOUT_S) -> int:
        if self.popen is None:
            return -1
        if self.returncode is None:
            self._sample_usage()
            self.popen.send_signal(signum)
            if not self._wait(timeout_s):
                log.error(
                    "%s ignored %s for %.0f s; killing it",
                    self.name,
                    signal.Signals(signum).name,
                    timeout_s,
                )
                self.forced = True
                self.popen.kill()
                self._wait(10.0)
                if self.popen.returncode is None:
                    self.popen.wait()
        return self.popen.returncode

    def _sample_usage(self) -> None:
        """CPU seconds used so far: tells a user which service loads the machine."""
        try:
            times = psutil.Process(self.popen.pid).cpu_times()  # type: ignore[union-attr]
        except psutil.Error:
            return
        self.cpu_s = times.user + times.system
        self.wall_s = time.monotonic() - self.started_s


def process_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime
