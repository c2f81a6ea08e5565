"""A service stops on its signal whichever of its threads the kernel hands it to.

The kernel may deliver a process-directed signal to any thread that does not block it,
one of Zenoh's too; the Python handler then runs only once the main thread runs Python
again. A main thread in an untimed wait never did: an optimizer outlived its SIGKILLed
launcher (PR_SET_PDEATHSIG's SIGHUP came, went to a Zenoh thread, and sat there)."""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from deploy.launch.endpoints import free_ports
from exolink.config import ExoConfig, ZenohConfig, dump_config
from tests.conftest import wait_until

pytestmark = pytest.mark.integration

SYS_TGKILL = 234  # x86_64


def tgkill(pid: int, tid: int, signum: int) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.syscall(SYS_TGKILL, pid, tid, signum) != 0:
        raise OSError(ctypes.get_errno(), "tgkill failed")


@pytest.mark.skipif(os.uname().machine != "x86_64", reason="tgkill syscall number is x86_64's")
@pytest.mark.parametrize("service", ["optimizer", "phase"])
def test_a_signal_taken_by_a_zenoh_thread_still_stops_the_service(
    tmp_path: Path, service: str
) -> None:
    (port,) = free_ports(1)
    config = ExoConfig(zenoh=ZenohConfig(listen=[f"tcp/127.0.0.1:{port}"]))
    config.run.stats_dir = str(tmp_path / "stats")
    path = tmp_path / "config.json"
    dump_config(config, path)
    log = (tmp_path / f"{service}.log").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "run", service, "--config", str(path)],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        log_path = tmp_path / f"{service}.log"
        assert wait_until(lambda: " up (zenoh" in log_path.read_text(), 60, 0.1), (
            log_path.read_text()
        )
        time.sleep(0.5)
        main_tid = proc.pid
        others = [t.id for t in psutil.Process(proc.pid).threads() if t.id != main_tid]
        assert others, "no thread besides the main one"
        sent = time.monotonic()
        tgkill(proc.pid, others[-1], signal.SIGHUP)
        proc.wait(timeout=10)
        print(
            f"{service} stopped {time.monotonic() - sent:.2f} s after SIGHUP to thread {others[-1]}"
        )
        assert proc.returncode == 0, log_path.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
