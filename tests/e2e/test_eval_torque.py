"""End to end: ``exo eval torque`` brings the stack up per speed and judges both legs."""

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.e2e

EXO = [sys.executable, "-m", "deploy.cli"]


def test_eval_torque_runs_the_default_stack_and_scores_each_leg(tmp_path):
    result = subprocess.run(
        [
            *EXO,
            "eval",
            "torque",
            "--speeds",
            "1.0",
            "--duration",
            "5",
            "--no-bench",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    table = json.loads((tmp_path / "torque_eval.json").read_text())
    (row,) = table["speeds"]
    assert row["speed_mps"] == 1.0
    assert set(row["per_side"]) == {"left", "right"}  # both legs by default
    for side, leg in row["per_side"].items():
        assert leg["rms_error_pct_of_peak"] is not None, (side, leg)
    assert (tmp_path / "torque_tracking.png").stat().st_size > 10_000
