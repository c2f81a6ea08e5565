"""End to end: a running ``exo up`` takes commands from its operator only, lets its
read-only observers in with the run's credentials, and a process without them reads
nothing and reaches nothing."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
import time

import pytest

from exolink import keys
from exolink.access import CREDENTIALS_FILE
from exolink.config import ZenohConfig, load_config
from exolink.zenoh_session import open_session
from tests.conftest import unique_can_channel

DEVICE_KEYS = keys.for_device()

pytestmark = pytest.mark.e2e

EXO = [sys.executable, "-m", "deploy.cli"]


def _monitor_endpoint(stack: subprocess.Popen, deadline_s: float) -> str:
    """The endpoint exo up prints, once the stream runs (every service is up)."""
    deadline = time.monotonic() + deadline_s
    assert stack.stdout is not None
    endpoint = None
    while time.monotonic() < deadline:
        line = stack.stdout.readline()
        if not line:
            break
        if "zenoh monitor endpoint" in line:
            endpoint = line.split()[-1]
        if "stream started" in line and endpoint is not None:
            return endpoint
    raise AssertionError("exo up never printed its monitor endpoint and started streaming")


def _exo(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*EXO, *args], capture_output=True, text=True, timeout=90, check=False)


@pytest.fixture(scope="module")
def access_run(tmp_path_factory):
    """One bilateral walk; the checks run against it while it streams."""
    tmp = tmp_path_factory.mktemp("access")
    run_dir = tmp / "run"
    stack = subprocess.Popen(
        [
            *EXO,
            "up",
            "--scenario",
            "walk-1.0",
            "--duration",
            "20",
            "--run-dir",
            str(run_dir),
            "--set",
            f"can.channel={unique_can_channel('acl')}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    results: dict[str, object] = {}
    try:
        monitor = _monitor_endpoint(stack, 60)
        torque = load_config(run_dir / "config-torque.json").zenoh.listen[0]
        mcap = tmp / "observer.mcap"
        results["recorder"] = _exo(
            "record",
            "--connect",
            monitor,
            "--run-dir",
            str(run_dir),
            "--no-can",
            "--duration",
            "3",
            "--out",
            str(mcap),
        )
        results["check"] = _exo("check", str(mcap), "--json")
        results["credentials_mode"] = stat.S_IMODE((run_dir / CREDENTIALS_FILE).stat().st_mode)
        results["operator"] = _exo("torque", "status", "--run-dir", str(run_dir))
        results["no_credentials"] = _exo("torque", "reset", "--connect", torque)
        # A peer with no credentials: connects to the torque service, subscribes to
        # everything and publishes a forged (and malformed) phase estimate.
        stranger = open_session(ZenohConfig(mode="peer", connect=[torque, monitor]))
        seen: list[str] = []
        stranger.declare_subscriber(DEVICE_KEYS.all_data, lambda s: seen.append(str(s.key_expr)))
        time.sleep(1.0)
        for _ in range(50):
            stranger.put(DEVICE_KEYS.phase("right"), b"\x02\x00forged")
            time.sleep(0.01)
        replies = list(stranger.get(f"{DEVICE_KEYS.torque_control}?action=reset", timeout=1.0))
        results["stranger_seen"] = [k for k in seen if k != DEVICE_KEYS.phase("right")]
        results["stranger_replies"] = len(replies)
        stranger.close()
        stack.communicate(timeout=120)
        results["returncode"] = stack.returncode
        results["report"] = json.loads((run_dir / "report.json").read_text())
    finally:
        if stack.poll() is None:
            stack.terminate()
            try:
                stack.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                stack.kill()
                stack.communicate(timeout=10)
    return results


def test_the_run_credentials_are_private(access_run) -> None:
    assert access_run["credentials_mode"] == 0o600


def test_the_operator_commands_the_torque_service(access_run) -> None:
    result = access_run["operator"]
    assert result.returncode == 0, result.stdout + result.stderr
    assert "left:" in result.stdout and "right:" in result.stdout


def test_a_command_without_the_operator_identity_is_refused(access_run) -> None:
    result = access_run["no_credentials"]
    assert result.returncode == 1
    assert "cannot reach" in result.stderr and "--run-dir" in result.stderr


def test_a_process_without_credentials_reads_nothing_and_reaches_nothing(access_run) -> None:
    assert access_run["stranger_seen"] == []
    assert access_run["stranger_replies"] == 0
    report = access_run["report"]
    assert access_run["returncode"] == 0
    # The forged estimates would have been counted (and dropped) as malformed.
    assert report["messages"]["malformed"] == 0


def test_an_observer_with_the_run_credentials_records_the_stack(access_run) -> None:
    result = access_run["recorder"]
    assert result.returncode == 0, result.stdout + result.stderr
    check = json.loads(access_run["check"].stdout)
    assert check["ok"], check
    for key in (
        DEVICE_KEYS.imu_frame,
        DEVICE_KEYS.phase("left"),
        DEVICE_KEYS.phase("right"),
        DEVICE_KEYS.torque_state("left"),
        DEVICE_KEYS.torque_state("right"),
    ):
        assert check["topics"][key]["messages"] > 500, key
