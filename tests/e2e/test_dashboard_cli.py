"""End to end: ``exo dashboard`` joins a running stack (Zenoh and the CAN bus) and
writes a valid rerun recording."""

import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import unique_can_channel

pytestmark = pytest.mark.e2e

EXO = [sys.executable, "-m", "deploy.cli"]


def _endpoint(stack: subprocess.Popen, deadline_s: float) -> str:
    deadline = time.monotonic() + deadline_s
    assert stack.stdout is not None
    while time.monotonic() < deadline:
        line = stack.stdout.readline()
        if not line:
            break
        if "zenoh monitor endpoint" in line:
            return line.split()[-1]
    raise AssertionError("exo up never printed its monitor endpoint")


def test_dashboard_records_a_running_bilateral_stack(tmp_path):
    channel = unique_can_channel("dash")
    stack = subprocess.Popen(
        [
            *EXO,
            "up",
            "--scenario",
            "walk-1.0",
            "--duration",
            "10",
            "--run-dir",
            str(tmp_path / "run"),
            "--set",
            f"can.channel={channel}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        endpoint = _endpoint(stack, 60)
        rrd = tmp_path / "live.rrd"
        result = subprocess.run(
            [
                *EXO,
                "dashboard",
                "--connect",
                endpoint,
                "--run-dir",
                str(tmp_path / "run"),
                "--set",
                f"can.channel={channel}",
                "--save",
                str(rrd),
                "--duration",
                "4",
            ],
            capture_output=True,
            text=True,
            timeout=90,
            check=False,
        )
        assert result.returncode == 0, result.stdout + result.stderr
        assert rrd.stat().st_size > 100_000
        rerun = Path(sys.executable).with_name("rerun")
        verify = subprocess.run(
            [str(rerun), "rrd", "verify", str(rrd)],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert verify.returncode == 0, verify.stdout + verify.stderr
        stack.communicate(timeout=90)
        assert stack.returncode == 0
    finally:
        if stack.poll() is None:
            stack.terminate()  # the launcher tears its services down on SIGTERM
            try:
                stack.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                stack.kill()
                stack.communicate(timeout=10)
