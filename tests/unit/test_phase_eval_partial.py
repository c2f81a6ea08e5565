"""``exo phase eval --dataset FILE.csv`` on partial recordings and at other input rates."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from offline.phase import cli
from offline.phase.eval_report import summary_rows
from offline.phase.evaluation import Case, evaluate, real_arrays, resolve_dataset
from services.phase.estimators import LEARNED, REGISTRY, create_estimator
from tests.csv_files import write_csv

runner = CliRunner()
CHEAP = {
    name: (lambda name=name: create_estimator(name)) for name in ("oscillator", "stride_timer")
}


@pytest.fixture(scope="module")
def walk_csv(tmp_path_factory) -> dict[str, np.ndarray]:
    from gaitsim.synthetic_source import GaitParams, generate

    data = generate(GaitParams(speed_mps=1.0), 12.0, 200.0, seed=8)
    cols = {"time_s": data["t_s"]}
    for side, tag in (("left", "lt"), ("right", "rt")):
        cols[f"thigh_pitch_{tag}_deg"] = np.degrees(data[f"{side}_thigh_angle_rad"])
        cols[f"shank_pitch_{tag}_deg"] = np.degrees(data[f"{side}_shank_angle_rad"])
        cols[f"phase_{tag}"] = data[f"{side}_phase_pct"]
    return cols


def test_a_left_thigh_recording_scores_the_thigh_estimator_and_skips_the_shank_one(
    walk_csv, tmp_path
) -> None:
    cols = {k: v for k, v in walk_csv.items() if k in ("time_s", "thigh_pitch_lt_deg", "phase_lt")}
    cols["thigh_pitch_rt_deg"] = np.full(len(cols["time_s"]), np.nan)
    path = write_csv(tmp_path / "mine.csv", cols)
    (case,) = resolve_dataset(str(path), ())
    assert case.name == "mine"  # not a gait-real file: default bundles
    results, traces = evaluate([case], CHEAP)
    osc = results["mine"]["oscillator"]
    assert np.isfinite(osc["pearson_r"]) and osc["samples"] > 1000
    assert osc["legs_skipped"] == {"right": "no thigh IMU"}
    assert len(traces["mine"]["oscillator"]) == 1
    assert results["mine"]["stride_timer"] == {
        "skipped": "needs shank IMU and ground truth on a leg; left: no shank IMU; "
        "right: no shank IMU"
    }
    rows = summary_rows(results, traces, list(CHEAP))
    assert rows["mine"]["stride_timer"]["skipped"].startswith("needs shank")
    assert rows["mine"]["oscillator"]["pearson_r"] == osc["pearson_r"]


def test_a_leg_without_truth_is_replayed_but_not_scored(walk_csv, tmp_path) -> None:
    cols = {k: v for k, v in walk_csv.items() if not k.startswith("phase")}
    path = write_csv(tmp_path / "untruthful.csv", cols)
    results, _ = evaluate(resolve_dataset(str(path), ()), CHEAP)
    for name in CHEAP:
        assert "no ground truth" in results["untruthful"][name]["skipped"]


def test_the_cli_reports_and_prints_a_skipped_estimator(walk_csv, tmp_path) -> None:
    cols = {k: v for k, v in walk_csv.items() if "shank" not in k}
    path = write_csv(tmp_path / "thighs.csv", cols)
    report = tmp_path / "r.json"
    result = runner.invoke(
        cli.phase_app,
        [
            "eval",
            "--estimator",
            "oscillator,stride_timer",
            "--dataset",
            str(path),
            "--report",
            str(report),
            "--plot",
            str(tmp_path / "p.png"),
        ],
    )
    assert result.exit_code == 0, result.output
    payload = json.loads(report.read_text())
    assert "skipped" in payload["cases"]["thighs"]["stride_timer"]
    assert "skipped" in payload["summary"]["thighs"]["stride_timer"]
    assert 0.0 < payload["summary"]["thighs"]["oscillator"]["pearson_r"] <= 1.0
    assert "skipped: needs shank" in " ".join(result.output.split())


def test_a_file_with_nothing_usable_is_a_clear_error(walk_csv, tmp_path) -> None:
    cols = {"time_s": walk_csv["time_s"], "phase_lt": walk_csv["phase_lt"]}
    path = write_csv(tmp_path / "empty.csv", cols)
    result = runner.invoke(
        cli.phase_app,
        ["eval", "--estimator", "oscillator", "--dataset", str(path), "--plot", str(tmp_path)],
    )
    assert result.exit_code != 0
    assert "nothing to replay" in " ".join(str(result.exception).split()) or (
        "nothing to replay" in result.output
    )


def test_estimators_come_from_the_registry() -> None:
    assert set(cli.ESTIMATORS) == set(REGISTRY)
    assert cli.ESTIMATORS[: len(LEARNED)] == LEARNED
    assert cli._parse_estimators("all") == list(cli.ESTIMATORS)


def test_gait_real_files_keep_their_loso_case_name_and_copies_do_not(tmp_path) -> None:
    real_dir = tmp_path / "gait-real"
    real_dir.mkdir()
    (real_dir / "healthy_x.csv").write_text("time_s\n")
    (tmp_path / "healthy_x.csv").write_text("time_s\n")
    assert [c.name for c in resolve_dataset(str(real_dir / "healthy_x.csv"), (), real_dir)] == [
        "gait-real/healthy_x"
    ]
    assert [c.name for c in resolve_dataset(str(tmp_path / "healthy_x.csv"), (), real_dir)] == [
        "healthy_x"
    ]
    assert [c.name for c in resolve_dataset("real", (), real_dir)] == ["gait-real/healthy_x"]
    assert [c.name for c in resolve_dataset(str(tmp_path), (), real_dir)] == ["healthy_x"]


def test_scores_at_100_and_1000_hz_agree_with_the_200_hz_original(shared, tmp_path) -> None:
    """A real file decimated to 100 Hz and upsampled to 1000 Hz (angles by spline, the
    phase from the original's heel strikes) scores as the original does."""
    from scipy.interpolate import CubicSpline

    src = shared / "data" / "gait-real" / "healthy_young.csv"
    names = src.read_text().splitlines()[0].split(",")
    table = np.loadtxt(src, delimiter=",", skiprows=1)[:4000]  # 20 s keeps the test short
    cols = {n: table[:, i] for i, n in enumerate(names) if not n.startswith("stride")}
    t = cols["time_s"]
    low = write_csv(tmp_path / "low.csv", {k: v[::2] for k, v in cols.items()})
    t_hi = np.arange(round(t[-1] * 1000) + 1) / 1000.0
    rows = np.clip(np.searchsorted(t, t_hi + 1e-9) - 1, 0, len(t) - 1)
    hi_cols = {"time_s": t_hi}
    for name, values in cols.items():
        if name.endswith("_deg"):
            hi_cols[name] = CubicSpline(t, values)(t_hi)
        elif name.startswith("contact"):
            hi_cols[name] = values[rows]  # phase then comes from these heel strikes
    high = write_csv(tmp_path / "high.csv", hi_cols)
    base = write_csv(tmp_path / "base.csv", cols)
    scores = {}
    for path in (base, low, high):
        arrays = real_arrays(path)
        results, _ = evaluate([Case(path.stem, ((lambda a=arrays: a),))], CHEAP)
        scores[path.stem] = results[path.stem]
    for name in CHEAP:
        r0 = scores["base"][name]["pearson_r"]
        e0 = scores["base"][name]["rmse_pct"]
        for other in ("low", "high"):
            assert scores[other][name]["pearson_r"] == pytest.approx(r0, abs=0.01), (name, other)
            assert scores[other][name]["rmse_pct"] == pytest.approx(e0, abs=0.5), (name, other)
