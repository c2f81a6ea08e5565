"""Datasets (npz + manifest) from scenarios, and the ``exo gait`` sub-commands."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from exolink.errors import ConfigError
from exolink.scenario import load_scenario
from gaitsim.datasets import (
    FORMAT,
    generate_arrays,
    load_dataset,
    load_manifest,
    write_dataset,
)
from gaitsim.imu_synthesis import SENSORS
from gaitsim.synthetic_source import generate, scenario_gait
from offline.gait.cli import gait_app, parse_seeds

runner = CliRunner()


def scenario_file(tmp_path: Path, body: str, name: str = "mine") -> Path:
    path = tmp_path / f"{name}.yaml"
    path.write_text(f"name: {name}\ndescription: test\n{body}")
    return path


@pytest.fixture(scope="module")
def abrupt_stop_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    manifest = write_dataset(
        "abrupt-stop", out, [0, 1], duration_s=12.0, rate_hz=200.0, command=["test"]
    )
    return out, manifest


def test_manifest_describes_every_file(abrupt_stop_set) -> None:
    out, manifest_path = abrupt_stop_set
    manifest = load_manifest(out)
    assert manifest_path == out / "manifest.json"
    assert manifest["format"] == FORMAT
    assert manifest["scenario"]["name"] == "abrupt-stop"
    assert manifest["rate_hz"] == 200.0 and manifest["duration_s"] == 12.0
    assert manifest["params"]["speed_mps"] == 1.0
    assert manifest["imu_errors"]["gyro_noise_rad_s"] > 0
    assert [f["seed"] for f in manifest["files"]] == [0, 1]
    prov = manifest["provenance"]
    assert prov["command"] == ["test"] and len(prov["scenario_sha256"]) == 64
    assert prov["numpy"] == np.__version__ and prov["created_utc"].endswith("+00:00")
    for entry in manifest["files"]:
        data = load_dataset(out / entry["file"])
        assert entry["samples"] == 2400
        assert {
            k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in data.items()
        } == entry["arrays"]


def test_files_hold_generate_output_with_storage_types(abrupt_stop_set) -> None:
    out, _ = abrupt_stop_set
    params, timeline = scenario_gait(load_scenario("abrupt-stop"))
    expected = generate(params, 12.0, 200.0, seed=1, timeline=timeline)
    data = load_dataset(out / "abrupt-stop-seed1.npz")
    assert set(expected) <= set(data)
    for key, value in expected.items():
        got = data[key]
        if key == "t_s":
            assert got.dtype == np.float64
            np.testing.assert_array_equal(got, value)
        elif value.dtype.kind == "f":
            assert got.dtype == np.float32
            np.testing.assert_array_equal(got, value.astype(np.float32), err_msg=key)
        else:
            np.testing.assert_array_equal(got, value, err_msg=key)
    for side, segment in SENSORS:
        assert data[f"{side}_{segment}_present"].all()
    # ground truth is there: the stop shows in the walking flag, heel strikes are flagged
    assert not data["left_walking"].all() and data["right_heel_strike"].sum() > 5


def test_seeds_differ(abrupt_stop_set) -> None:
    out, _ = abrupt_stop_set
    a = load_dataset(out / "abrupt-stop-seed0.npz")
    b = load_dataset(out / "abrupt-stop-seed1.npz")
    assert not np.array_equal(a["left_heel_strike"], b["left_heel_strike"])


def test_duration_beyond_the_scenario_continues_steady_walking(tmp_path) -> None:
    path = scenario_file(
        tmp_path,
        "duration_s: 4\ngait: {speed_mps: 1.2}\n"
        "events: [{t: 1.0, action: stop, duration_s: 1.0}]\n",
    )
    data = generate_arrays(load_scenario(path), 0, 20.0, 100.0)
    assert len(data["t_s"]) == 2000
    later = data["t_s"] > 6.0
    assert data["left_walking"][later].all() and data["right_walking"][later].all()
    assert data["speed_mps"][later].mean() == pytest.approx(1.2, rel=0.05)
    short = generate_arrays(load_scenario(path), 0, None, 100.0)
    assert len(short["t_s"]) == 400  # default: the scenario's own duration


def test_scenario_sensor_faults_are_in_the_dataset(tmp_path) -> None:
    path = scenario_file(
        tmp_path,
        "duration_s: 3\nevents:\n"
        "  - {t: 1.0, action: imu_fault, side: right, segment: shank,"
        " fault: dropout, duration_s: 0.5}\n"
        "  - {t: 2.0, action: imu_fault, side: left, segment: thigh,"
        " fault: nan, duration_s: 0.25}\n",
    )
    write_dataset(path, tmp_path / "out", [3], rate_hz=200.0)
    data = load_dataset(tmp_path / "out" / "mine-seed3.npz")
    t = data["t_s"]
    drop = (t >= 1.0) & (t < 1.5)
    assert np.array_equal(~data["right_shank_present"], drop)
    assert np.isnan(data["right_shank_gyro"][drop]).all()
    assert not np.isnan(data["right_shank_gyro"][~drop]).any()
    nan = (t >= 2.0) & (t < 2.25)
    assert data["left_thigh_present"].all()
    assert np.array_equal(np.isnan(data["left_thigh_accel"][:, 0]), nan)


@pytest.mark.parametrize(
    "kwargs",
    [{"seeds": [0, 0]}, {"seeds": []}, {"seeds": [-1]}, {"duration_s": -1.0}, {"rate_hz": 5.0}],
)
def test_invalid_requests_raise_config_error(tmp_path, kwargs) -> None:
    with pytest.raises(ConfigError):
        write_dataset("walk-1.0", tmp_path, **{"duration_s": 1.0, **kwargs})


def test_manifest_of_another_format_is_refused(tmp_path) -> None:
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(ConfigError, match="format"):
        load_manifest(tmp_path)
    with pytest.raises(ConfigError):
        load_manifest(tmp_path / "absent")


def test_generation_is_fast_enough_for_an_hour_in_a_minute(tmp_path) -> None:
    """The requirement scaled down: 2 minutes at 500 Hz (generate + compress) in < 2 s CPU."""
    started = time.process_time()
    write_dataset("walk-1.0", tmp_path, [0], duration_s=120.0, rate_hz=500.0)
    assert time.process_time() - started < 2.0


# --- CLI ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text, seeds", [("0,1,2", [0, 1, 2]), ("0-3,7", [0, 1, 2, 3, 7]), ("5", [5]), ("1, 2,", [1, 2])]
)
def test_parse_seeds(text, seeds) -> None:
    assert parse_seeds(text) == seeds


def test_cli_generate_writes_files_and_reports(tmp_path) -> None:
    path = scenario_file(tmp_path, "duration_s: 2\n")
    result = runner.invoke(
        gait_app,
        [
            "generate",
            "--scenario",
            str(path),
            "--out",
            str(tmp_path / "set"),
            "--seeds",
            "0-1",
            "--duration",
            "3",
            "--rate",
            "200",
        ],
    )
    assert result.exit_code == 0, result.output
    manifest = load_manifest(tmp_path / "set")
    assert [f["file"] for f in manifest["files"]] == ["mine-seed0.npz", "mine-seed1.npz"]
    assert manifest["files"][0]["samples"] == 600
    assert "manifest" in result.output


@pytest.mark.parametrize("args", [["--seeds", "x"], ["--scenario", "no-such-scenario"]])
def test_cli_generate_rejects_bad_arguments(tmp_path, args) -> None:
    base = {"--scenario": "walk-1.0", "--out": str(tmp_path), "--duration": "1"}
    for key, value in zip(args[::2], args[1::2], strict=True):
        base[key] = value
    result = runner.invoke(gait_app, ["generate", *[x for kv in base.items() for x in kv]])
    assert result.exit_code == 2


def test_cli_compare_real_writes_a_png_and_prints_r(shared, tmp_path) -> None:
    out = tmp_path / "img" / "cmp.png"
    result = runner.invoke(
        gait_app,
        [
            "compare-real",
            "--out",
            str(out),
            "--real",
            str(shared / "data" / "gait-real" / "healthy_young.csv"),
            "--duration",
            "30",
        ],
    )
    assert result.exit_code == 0, result.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
    assert "healthy_young" in result.output and "0.99" in result.output


def test_cli_compare_real_needs_the_file(tmp_path) -> None:
    result = runner.invoke(
        gait_app,
        ["compare-real", "--out", str(tmp_path / "x.png"), "--real", str(tmp_path / "absent.csv")],
    )
    assert result.exit_code == 2 and "not found" in " ".join(result.output.split())
