"""Training is seeded and deterministic on CPU; the data never reuses evaluation seeds."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from exolink.errors import ConfigError  # noqa: E402
from offline.phase.evaluation import EVAL_SEEDS  # noqa: E402
from offline.phase.training import (  # noqa: E402
    TrainConfig,
    folds,
    split_trials,
    state_arrays,
    train,
)
from offline.phase.training_data import DEFAULT_SEED_BASE, make_trials, random_scenario  # noqa: E402
from services.phase.features import FeatureSpec  # noqa: E402
from services.phase.model_bundle import load_bundle, save_bundle  # noqa: E402

TINY = dict(
    max_epochs=1,
    chunk_frames=60,
    burn_in_frames=20,
    cnn_batches_per_epoch=3,
    cnn_batch_size=64,
    window_frames=10,
)


@pytest.fixture(scope="module")
def tiny_data() -> tuple[list, list, FeatureSpec]:
    spec = FeatureSpec()
    seqs = make_trials(2, spec, duration_s=3.0)
    return [s for s in seqs if s.trial == 0], [s for s in seqs if s.trial == 1], spec


@pytest.mark.parametrize("model", ["lstm", "cnn"])
def test_training_is_deterministic(model: str, tiny_data) -> None:
    tr, va, spec = tiny_data
    cfg = TrainConfig(model=model, **TINY)  # type: ignore[arg-type]
    a = state_arrays(train(tr, va, cfg, spec))
    b = state_arrays(train(tr, va, cfg, spec))
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    other = state_arrays(train(tr, va, TrainConfig(model=model, seed=1, **TINY), spec))  # type: ignore[arg-type]
    assert any(not np.array_equal(a[k], other[k]) for k in a if k.startswith(("lstm", "conv")))


def test_normalisation_comes_from_training_data_only(tiny_data) -> None:
    tr, va, spec = tiny_data
    result = train(tr, va, TrainConfig(**TINY), spec)  # type: ignore[arg-type]
    x = np.concatenate([s.features for s in tr])
    np.testing.assert_allclose(result.norm_mean, x.mean(axis=0))
    np.testing.assert_allclose(result.norm_std, x.std(axis=0))


def test_bundle_round_trip_keeps_weights_and_card(tiny_data, tmp_path) -> None:
    tr, va, spec = tiny_data
    result = train(tr, va, TrainConfig(**TINY), spec)  # type: ignore[arg-type]
    card = {
        "architecture": {"model": "lstm", "head": "cossin", "window_frames": 0},
        "features": spec.to_dict(),
    }
    path = save_bundle(tmp_path / "m.npz", state_arrays(result), card)
    bundle = load_bundle(path)
    assert bundle.kind == "lstm" and bundle.spec == spec
    np.testing.assert_array_equal(bundle.norm_mean, result.norm_mean)


def test_training_seeds_never_overlap_evaluation_seeds() -> None:
    assert min(random_scenario(i).seed for i in range(200)) >= DEFAULT_SEED_BASE
    assert max(EVAL_SEEDS) < DEFAULT_SEED_BASE
    a, b = random_scenario(3), random_scenario(3)
    assert a == b  # a pure function of the index


def test_splits_and_folds_partition_the_trials() -> None:
    trials = list(range(23))
    tr, va = split_trials(trials, 0.1, seed=0)
    assert sorted(tr + va) == trials and len(va) == 2
    k = folds(trials, 10, seed=0)
    assert len(k) == 10 and sorted(t for f in k for t in f) == trials


def test_config_rejects_the_impossible() -> None:
    with pytest.raises(ConfigError):
        TrainConfig(max_epochs=1001)
    with pytest.raises(ConfigError):
        TrainConfig(model="transformer")


def test_an_ensemble_keeps_every_restart_best_first_and_its_card_says_so(tmp_path) -> None:
    from offline.phase.train_pipeline import PipelineConfig, run

    cfg = TrainConfig(model="cnn", **TINY)  # type: ignore[arg-type]
    pipe = PipelineConfig(
        n_trials=3,
        trial_duration_s=3.0,
        restarts=3,
        ensemble=True,
        val_fraction=0.34,
        calibrate_trials=1,
    )
    summary = run(tmp_path / "e.npz", cfg, pipe, FeatureSpec())
    bundle = load_bundle(tmp_path / "e.npz")
    card = bundle.card
    tried = card["training"]["restarts"]
    assert len(bundle.members) == card["architecture"]["ensemble_members"] == 3
    by_loss = sorted(tried, key=lambda r: r["best_validation_loss"])
    assert card["training"]["ensemble"]["members_torch_seeds"] == [r["torch_seed"] for r in by_loss]
    assert card["training"]["seed"] == by_loss[0]["torch_seed"]
    # Member 0 is the single best network, the one a plain --restarts run keeps.
    best = summary["result"].model.state_dict()
    for name, value in best.items():
        np.testing.assert_array_equal(bundle.members[0][name], value.numpy())
    assert any(
        not np.array_equal(bundle.members[0][n], bundle.members[1][n]) for n in bundle.members[0]
    )
    assert "output_lag_s" in card["calibration"]


def test_start_up_windows_repeat_the_anchor_frame_as_the_live_ring_does():
    from offline.phase.training import _startup_windows

    frames, targets = _startup_windows(n=45, w=5, every=20)
    # Anchors 0 and 20; window j has j + 1 real frames after w - 1 - j copies of the anchor.
    assert frames.shape == (2 * 4, 5) and list(targets) == [0, 1, 2, 3, 20, 21, 22, 23]
    assert frames[0].tolist() == [0, 0, 0, 0, 0]
    assert frames[2].tolist() == [0, 0, 0, 1, 2]
    assert frames[7].tolist() == [20, 20, 21, 22, 23]
    assert (frames[:, -1] == targets).all()  # each window ends at its target frame
