"""Leave-one-subject-out training on real recordings, and the output-lag calibration."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from exolink.errors import ConfigError  # noqa: E402
from exolink.scenario import load_scenario  # noqa: E402
from gaitsim.datasets import generate_arrays  # noqa: E402
from offline.phase.evaluation import check_never_seen, run_leg  # noqa: E402
from offline.phase.train_pipeline import PipelineConfig, run  # noqa: E402
from offline.phase.training import TrainConfig  # noqa: E402
from offline.phase.training_data import REAL_TRIAL_BASE, make_real_trials  # noqa: E402
from services.phase.features import FeatureSpec  # noqa: E402
from services.phase.learned_estimator import LearnedPhaseEstimator  # noqa: E402
from services.phase.model_bundle import default_path, load_bundle  # noqa: E402

TINY = dict(
    max_epochs=1,
    chunk_frames=60,
    burn_in_frames=20,
    cnn_batches_per_epoch=3,
    cnn_batch_size=64,
    window_frames=10,
)
FILES = ("healthy_young", "healthy_middle", "healthy_old")


@pytest.fixture
def short_real(shared, tmp_path):
    """The first 8 s of each gait-real file (keeps the tests fast)."""
    out = []
    for stem in FILES:
        src = shared / "data" / "gait-real" / f"{stem}.csv"
        if not src.is_file():
            pytest.skip(f"{src} not found")
        lines = src.read_text().splitlines()[: 1 + 8 * 200]
        dst = tmp_path / f"{stem}.csv"
        dst.write_text("\n".join(lines) + "\n")
        out.append(dst)
    return out


def test_output_lag_reports_the_phase_of_lag_seconds_earlier() -> None:
    arrays = generate_arrays(load_scenario("walk-1.0"), 7, duration_s=4.0)
    bundle = load_bundle(default_path("lstm"))
    a = run_leg(LearnedPhaseEstimator(bundle, output_lag_s=0.0), arrays, "left")
    est = LearnedPhaseEstimator(bundle, output_lag_s=0.004)
    b = run_leg(est, arrays, "left")
    walking = ~a.est_standing & ~b.est_standing
    assert walking.sum() > 1000
    diff = (a.est_phase - b.est_phase + 50.0) % 100.0 - 50.0
    # rate 25-500 %/s over 4 ms: between 0.1 and 2 % later
    assert np.all((diff[walking] > 0.09) & (diff[walking] < 2.01))


def test_real_trials_cover_only_defined_phase_and_are_augmented(short_real) -> None:
    spec = FeatureSpec()
    seqs = make_real_trials(short_real[:1], 2, spec, seed=0, file_ids=[2])
    assert sorted({s.trial for s in seqs}) == [REAL_TRIAL_BASE + 200, REAL_TRIAL_BASE + 201]
    for s in seqs:
        assert np.isfinite(s.phase_pct).all() and s.walking.all()
    lengths = {s.trial: len(s.features) for s in seqs if s.side == "left"}
    assert lengths[REAL_TRIAL_BASE + 200] != lengths[REAL_TRIAL_BASE + 201]  # time warp


def test_loso_folds_never_train_on_their_held_out_file(short_real, tmp_path) -> None:
    cfg = TrainConfig(model="lstm", **TINY)
    pipe = PipelineConfig(
        n_trials=2,
        trial_duration_s=3.0,
        mode="loso",
        real_files=tuple(str(p) for p in short_real),
        real_copies=2,
        only_held_out=("healthy_middle",),
        calibrate_trials=1,
    )
    summary = run(tmp_path / "out", cfg, pipe, FeatureSpec())
    assert [f["held_out"] for f in summary["folds"]] == ["healthy_middle"]
    path = tmp_path / "out" / "lstm_loso_healthy_middle.npz"
    card = load_bundle(path).card
    assert card["loso"]["held_out_real_file"] == "healthy_middle"
    assert sorted(card["loso"]["real_training_files"]) == ["healthy_old", "healthy_young"]
    held_id = card["loso"]["real_file_ids"]["healthy_middle"]
    used = card["training"]["train_trials"] + card["training"]["validation_trials"]
    real_used = [t for t in used if t >= REAL_TRIAL_BASE]
    assert real_used and all((t - REAL_TRIAL_BASE) // 100 != held_id for t in real_used)
    assert "output_lag_s" in card["calibration"]
    assert sorted(card["calibration"]["fitted_on"]["real_train_files"]) == [
        "healthy_old",
        "healthy_young",
    ]
    assert check_never_seen(card, "healthy_middle")["held_out_real_file"] == "healthy_middle"
    with pytest.raises(ConfigError):
        check_never_seen(card, "healthy_young")


def test_synthetic_only_cards_are_valid_for_every_recording() -> None:
    card = {"training": {"data": "60 augmented synthetic trials ...; no real recordings"}}
    assert check_never_seen(card, "healthy_old")["held_out_real_file"] is None
    with pytest.raises(ConfigError):
        check_never_seen({"training": {"data": "something else"}}, "healthy_old")


def test_restarts_keep_the_lowest_validation_loss_on_one_split(tmp_path) -> None:
    cfg = TrainConfig(model="lstm", **{**TINY, "max_epochs": 2})
    pipe = PipelineConfig(n_trials=4, trial_duration_s=3.0, calibrate_trials=1, restarts=3)
    summary = run(tmp_path / "m.npz", cfg, pipe, FeatureSpec())
    training = summary["card"]["training"]
    tried = training["restarts"]
    assert [r["torch_seed"] for r in tried] == [0, 1, 2]
    losses = [r["best_validation_loss"] for r in tried]
    assert len(set(losses)) == 3  # the seeds do train differently
    kept = min(tried, key=lambda r: r["best_validation_loss"])
    assert training["seed"] == kept["torch_seed"] and training["split_seed"] == 0
    assert training["best_validation_loss"] == kept["best_validation_loss"]
    # the split comes from --seed, not from the restart: same trials as a plain run of seed 0
    plain = run(None, cfg, PipelineConfig(n_trials=4, trial_duration_s=3.0), FeatureSpec())
    assert training["train_trials"] == plain["card"]["training"]["train_trials"]
    assert "restarts" not in plain["card"]["training"]
