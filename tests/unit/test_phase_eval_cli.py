"""``exo phase eval`` on a dataset given as a file: it is scored, printed and reported."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from offline.gait.cli import gait_app
from offline.phase.cli import phase_app

runner = CliRunner()


def test_a_dataset_file_gets_its_own_summary_row(tmp_path) -> None:
    made = runner.invoke(
        gait_app,
        [
            "generate",
            "--scenario",
            "walk-1.0",
            "--out",
            str(tmp_path / "set"),
            "--seeds",
            "3",
            "--duration",
            "12",
        ],
    )
    assert made.exit_code == 0, made.output
    (npz,) = sorted((tmp_path / "set").glob("*.npz"))
    report = tmp_path / "r.json"
    result = runner.invoke(
        phase_app,
        [
            "eval",
            "--estimator",
            "stride_timer",
            "--dataset",
            str(npz),
            "--report",
            str(report),
            "--plot",
            str(tmp_path / "p.png"),
        ],
    )
    assert result.exit_code == 0, result.output
    payload = json.loads(report.read_text())
    row = payload["summary"][npz.stem]["stride_timer"]
    assert row["pearson_r"] == payload["cases"][npz.stem]["stride_timer"]["pearson_r"]
    assert 0.3 < row["pearson_r"] < 1.0
    assert "target_pearson_r" in row and row["target_pearson_r"] is None
    assert npz.stem in result.output


def test_members_of_a_single_network_bundle_beyond_one_are_refused(tmp_path) -> None:
    result = runner.invoke(
        phase_app,
        [
            "eval",
            "--estimator",
            "lstm",
            "--dataset",
            "synthetic-walk-1.0",
            "--members",
            "2",
            "--report",
            str(tmp_path / "r.json"),
        ],
    )
    assert result.exit_code == 2
    assert "member" in result.output
