"""End to end: ``exo up --device NAME`` puts the whole stack, its recording and its
commands under that device's keys (docs/messages.md, "Keys")."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tests.e2e.test_exo_up import ENV, EXO, run_exo_up

pytestmark = pytest.mark.e2e

DEVICE = "ward-2"


@pytest.fixture(scope="module")
def device_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, str, Path]:
    tmp = tmp_path_factory.mktemp("device")
    recording = tmp / "r.mcap"
    report, output = run_exo_up(
        tmp,
        "--scenario",
        "walk-1.0",
        "--duration",
        "6",
        "--device",
        DEVICE,
        "--record",
        str(recording),
    )
    return report, output, recording


def exo(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*EXO, *args], capture_output=True, text=True, timeout=120, env=ENV, check=False
    )


def test_every_key_the_stack_publishes_is_the_devices(device_run) -> None:
    report, output, _ = device_run
    assert all(s["exit_code"] == 0 for s in report["services"].values()), output
    assert report["device"] == DEVICE
    published = report["messages"]["published"]
    assert published and all(key.startswith(f"exo/{DEVICE}/") for key in published), published
    assert published[f"exo/{DEVICE}/imu"] > 0
    # The chain ran on those keys: torque followed the phase it received.
    assert report["torque"]["rms_error_pct_of_peak"] < 3.0
    assert report["messages"]["dropped"] == 0 and report["messages"]["malformed"] == 0


def test_the_recording_keeps_the_device_and_is_checked_per_device(device_run) -> None:
    _, _, recording = device_run
    with recording.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    channels = list(summary.channels.values())
    zenoh_channels = [c for c in channels if c.metadata.get("source") == "zenoh"]
    assert zenoh_channels
    for channel in zenoh_channels:
        assert channel.topic.startswith(f"exo/{DEVICE}/"), channel.topic
        assert channel.metadata["device"] == DEVICE
    [can] = [c for c in channels if c.metadata.get("source") == "can"]
    assert can.metadata["device"] == DEVICE

    mine = exo("check", str(recording), "--device", DEVICE, "--json")
    assert mine.returncode == 0, mine.stdout + mine.stderr
    checked = json.loads(mine.stdout)
    assert checked["sequence_gaps"] == 0
    assert list(checked["devices"]) == [DEVICE]
    other = exo("check", str(recording), "--device", "exo1", "--json")
    assert other.returncode == 1
    assert "no message of device 'exo1'" in " ".join(json.loads(other.stdout)["problems"])

    traced = exo("trace", str(recording), "--device", DEVICE, "--json")
    assert traced.returncode == 0, traced.stderr
    assert json.loads(traced.stdout)["hops_ms"]["imu_to_can"]["count"] > 0


def test_a_bad_device_name_is_refused_before_anything_starts(tmp_path: Path) -> None:
    result = subprocess.run(
        [*EXO, "up", "--duration", "1", "--device", "a/b", "--run-dir", str(tmp_path / "run")],
        capture_output=True,
        text=True,
        timeout=60,
        env=ENV,
        check=False,
    )
    assert result.returncode != 0
    assert "device name 'a/b'" in result.stdout + result.stderr
    assert not (tmp_path / "run" / "logs").exists()
