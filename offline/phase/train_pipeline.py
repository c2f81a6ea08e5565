"""One command's worth of training: trials → split/folds → network → bundle + model card."""

from __future__ import annotations

import platform
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from offline.phase.training import (
    Progress,
    TrainConfig,
    TrainResult,
    config_dict,
    folds,
    split_trials,
    state_arrays,
    train,
)
from offline.phase.training_data import (
    DEFAULT_SEED_BASE,
    REAL_TRIAL_BASE,
    Sequence,
    make_real_trials,
    make_trials,
    real_trial_arrays,
    trial_arrays,
)
from services.phase.estimators import bundle_name
from services.phase.features import FeatureSpec
from services.phase.model_bundle import save_bundle


@dataclass(frozen=True)
class PipelineConfig:
    n_trials: int = 60
    trial_duration_s: float = 30.0
    seed_base: int = DEFAULT_SEED_BASE
    val_fraction: float = 0.1
    mode: str = "single"  # "single", "kfold", "loto", "loso"
    k: int = 10
    max_folds: int | None = None  # loto/kfold: stop after this many folds (time budget)
    # loso: real recordings (gait-real CSVs); each fold trains on the synthetic corpus plus
    # every file but one and is saved as {bundle name}_loso_{held-out stem}.npz in out_dir
    # (estimators.bundle_name: lstm, cnn, lstm_thigh, …).
    real_files: tuple[str, ...] = ()
    real_copies: int = 6
    only_held_out: tuple[str, ...] = ()  # loso: train only these folds (stems)
    # Synthetic training trials used to fit the output lag (the first N; 60 = all of the
    # default corpus): the lag is a property of the network over the whole population.
    calibrate_trials: int = 60
    # Trainings per model, torch seeds seed, seed+1, …; the split and the augmentation keep
    # ``seed``. The one with the lowest validation loss is kept (restarts_best), or, with
    # ``ensemble``, all of them, best first, their outputs averaged at inference.
    restarts: int = 1
    ensemble: bool = False


def _select(seqs: list[Sequence], trials: list[int]) -> list[Sequence]:
    keep = set(trials)
    return [s for s in seqs if s.trial in keep]


def fold_score(
    result: TrainResult | list[TrainResult],
    seqs: list[Sequence],
    cfg: TrainConfig,
    spec: FeatureSpec,
) -> dict[str, float | None]:
    """Pearson r / circular RMSE of the torch model (or the ensemble of several: outputs
    averaged) on held-out sequences (frame level)."""
    from exolink.metrics import circular_rmse_pct, pearson_r
    from offline.phase.torch_reference import predict_ensemble

    members = result if isinstance(result, list) else [result]
    est, tru = [], []
    for s in seqs:
        phase, _ = predict_ensemble(members, s.features, cfg)
        walking = s.walking.copy()
        walking[: cfg.burn_in_frames] = False
        est.append(phase[walking])
        tru.append(s.phase_pct[walking])
    e, t = np.concatenate(est), np.concatenate(tru)
    return {"pearson_r": pearson_r(e, t), "rmse_pct": circular_rmse_pct(e, t)}


def calibrate(
    path: Path,
    spec: FeatureSpec,
    pipe: PipelineConfig,
    train_trials: list[int],
    real_paths: Iterable[Path] = (),
) -> dict[str, Any]:
    """Fit the output lag of a saved bundle on training data only and store it in its card
    (offline/phase/calibration.py): the first ``calibrate_trials`` synthetic training
    trials plus the un-warped first copy of each real training file."""
    import json

    from offline.phase.calibration import fit_output_lag
    from services.phase.model_bundle import load_bundle

    bundle = load_bundle(path)
    synthetic = [t for t in train_trials if t < REAL_TRIAL_BASE][: pipe.calibrate_trials]
    recordings = [trial_arrays(t, spec, pipe.seed_base, pipe.trial_duration_s) for t in synthetic]
    recordings += [real_trial_arrays(p, 0, spec, 0) for p in real_paths]
    fit = fit_output_lag(bundle, recordings)
    fit["fitted_on"] = {
        "synthetic_train_trials": synthetic,
        "real_train_files": [p.stem for p in real_paths],
    }
    card_path = Path(path).with_suffix(".json")
    card = json.loads(card_path.read_text())
    card["calibration"] = fit
    card_path.write_text(json.dumps(card, indent=2, allow_nan=False) + "\n")
    return fit


def train_restarts(
    train_seqs: list[Sequence],
    val_seqs: list[Sequence],
    cfg: TrainConfig,
    spec: FeatureSpec,
    restarts: int,
    progress: Progress | None = None,
) -> tuple[list[tuple[TrainResult, TrainConfig]], list[dict[str, Any]]]:
    """Train ``restarts`` times (torch seeds ``cfg.seed + r``) on the same data; every
    run, lowest validation loss first (the first stays first on ties), and the log."""
    runs: list[tuple[TrainResult, TrainConfig]] = []
    tried = []
    for r in range(max(1, restarts)):
        run_cfg = replace(cfg, seed=cfg.seed + r)
        result = train(train_seqs, val_seqs, run_cfg, spec, progress)
        tried.append(
            {
                "torch_seed": run_cfg.seed,
                "epochs": result.epochs,
                "best_validation_loss": result.best_val_loss,
            }
        )
        runs.append((result, run_cfg))
    runs.sort(key=lambda run: run[0].best_val_loss)
    return runs, tried


def restarts_best(
    train_seqs: list[Sequence],
    val_seqs: list[Sequence],
    cfg: TrainConfig,
    spec: FeatureSpec,
    restarts: int,
    progress: Progress | None = None,
) -> tuple[TrainResult, TrainConfig, list[dict[str, Any]]]:
    """Train ``restarts`` times (torch seeds ``cfg.seed + r``) on the same data; keep the
    lowest validation loss. Validation data only decides, never the evaluation."""
    runs, tried = train_restarts(train_seqs, val_seqs, cfg, spec, restarts, progress)
    return runs[0][0], runs[0][1], tried


def _kept(runs: list[tuple[TrainResult, TrainConfig]], pipe: PipelineConfig) -> list[TrainResult]:
    return [r for r, _ in runs] if pipe.ensemble else [runs[0][0]]


def _bundle_arrays(members: list[TrainResult]) -> dict[str, np.ndarray]:
    """Member 0's arrays under their torch names, member k's as ``member{k}.{name}``
    (model_bundle.ModelBundle.members); one input normalisation for all of them."""
    arrays = state_arrays(members[0])
    for k, result in enumerate(members[1:], start=1):
        if not (
            np.array_equal(result.norm_mean, members[0].norm_mean)
            and np.array_equal(result.norm_std, members[0].norm_std)
        ):
            raise ValueError("ensemble members must share one input normalisation")
        arrays.update(
            {
                f"member{k}.{name}": v
                for name, v in state_arrays(result).items()
                if not name.startswith("norm_")
            }
        )
    return arrays


def _record_members(
    card: dict[str, Any], runs: list[tuple[TrainResult, TrainConfig]], members: list[TrainResult]
) -> None:
    if len(members) > 1:
        card["architecture"]["ensemble_members"] = len(members)
        card["training"]["ensemble"] = {
            "members_torch_seeds": [c.seed for _, c in runs[: len(members)]],
            "combination": "mean of the members' raw head outputs (cos, sin, standing "
            "logit), then decoded",
        }


def _card(
    cfg: TrainConfig,
    pipe: PipelineConfig,
    spec: FeatureSpec,
    result: TrainResult,
    tr_trials: list[int],
    va_trials: list[int],
    val_score: dict[str, Any],
    mode: str,
    data: str,
) -> dict[str, Any]:
    return {
        "architecture": {
            "model": cfg.model,
            "head": cfg.head,
            "window_frames": cfg.window_frames if cfg.model == "cnn" else 0,
        },
        "features": spec.to_dict(),
        "channels": list(spec.channels),
        "training": {
            **config_dict(cfg),
            "mode": mode,
            "data": data,
            "train_trials": tr_trials,
            "validation_trials": va_trials,
            "epochs": result.epochs,
            "stop_reason": result.stop_reason,
            "best_validation_loss": result.best_val_loss,
            "train_seconds": round(result.train_seconds, 1),
            "torch": torch.__version__,
            "python": platform.python_version(),
        },
        "validation_metrics": val_score,
    }


def _synthetic_data_text(pipe: PipelineConfig) -> str:
    return (
        f"{pipe.n_trials} augmented synthetic trials of "
        f"{pipe.trial_duration_s:g} s from "
        "offline.phase.training_data.random_scenario (children to adults, "
        "0.3-2.0 m/s, normal and crouch gait, abrupt stops, speed changes), "
        f"scenario seeds {pipe.seed_base}..{pipe.seed_base + pipe.n_trials - 1}"
    )


def _record_restarts(card: dict[str, Any], cfg: TrainConfig, tried: list[dict[str, Any]]) -> None:
    """The split/augmentation seed and every restart (``seed`` is the kept torch seed)."""
    card["training"]["split_seed"] = cfg.seed
    if len(tried) > 1:
        card["training"]["restarts"] = tried


def run_loso(
    out_dir: Path,
    cfg: TrainConfig,
    pipe: PipelineConfig,
    spec: FeatureSpec,
    progress: Progress | None = None,
    on_fold: Callable[[int, int, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Leave one real recording out: per file, train on synthetic + the other files."""
    from offline.phase.evaluation import REAL_HIP_CLOCK

    paths = [Path(p) for p in pipe.real_files]
    if len(paths) < 2:
        raise ValueError("loso needs at least two real files")
    seqs = make_trials(pipe.n_trials, spec, pipe.seed_base, pipe.trial_duration_s)
    trials = sorted({s.trial for s in seqs})
    syn_tr, syn_va = split_trials(trials, pipe.val_fraction, cfg.seed)
    real = make_real_trials(paths, pipe.real_copies, spec, cfg.seed)
    folds_out = []
    held_list = [p for p in paths if not pipe.only_held_out or p.stem in pipe.only_held_out]
    for i, held in enumerate(held_list):
        fid_held = paths.index(held)
        others = [p for p in paths if p != held]
        # Every copy of the training files trains, except the last copy of each, which
        # validates (with the synthetic validation trials) for early stopping. The
        # held-out file is in neither.
        tr_real = sorted(
            {
                s.trial
                for s in real
                if (s.trial - REAL_TRIAL_BASE) // 100 != fid_held
                and (s.trial - REAL_TRIAL_BASE) % 100 < pipe.real_copies - 1
            }
        )
        va_real = sorted(
            {
                s.trial
                for s in real
                if (s.trial - REAL_TRIAL_BASE) // 100 != fid_held
                and (s.trial - REAL_TRIAL_BASE) % 100 == pipe.real_copies - 1
            }
        )
        pool = seqs + [s for s in real if s.trial in set(tr_real) | set(va_real)]
        tr_trials, va_trials = syn_tr + tr_real, syn_va + va_real
        runs, tried = train_restarts(
            _select(pool, tr_trials), _select(pool, va_trials), cfg, spec, pipe.restarts, progress
        )
        (result, run_cfg), members = runs[0], _kept(runs, pipe)
        val_score = fold_score(members, _select(pool, va_trials), run_cfg, spec)
        data = (
            _synthetic_data_text(pipe) + f"; plus {pipe.real_copies - 1} augmented replays "
            f"(time warp, mounting, misalignment, noise; training_data.real_trial_arrays; "
            f"hip timed by the thighs' crossings) "
            f"of each of the real recordings {[p.stem for p in others]} "
            f"(one more replay each for validation); {held.stem} NOT used"
        )
        card = _card(
            run_cfg,
            pipe,
            spec,
            result,
            tr_trials,
            va_trials,
            val_score,
            "leave-one-subject-out fold (real recordings), trial-level "
            "train/validation split with early stopping",
            data,
        )
        _record_restarts(card, cfg, tried)
        _record_members(card, runs, members)
        card["loso"] = {
            "held_out_real_file": held.stem,
            "real_training_files": [p.stem for p in others],
            "real_file_ids": {p.stem: k for k, p in enumerate(paths)},
            "real_replay_hip_clock": REAL_HIP_CLOCK,
        }
        target = out_dir / f"{bundle_name(cfg.model, spec.input_set)}_loso_{held.stem}.npz"
        save_bundle(target, _bundle_arrays(members), card)
        fit = calibrate(target, spec, pipe, tr_trials, others)
        score = {
            "held_out": held.stem,
            "path": str(target),
            "epochs": result.epochs,
            "train_seconds": round(result.train_seconds, 1),
            "validation": val_score,
            "output_lag_samples": fit["output_lag_samples"],
        }
        folds_out.append(score)
        if on_fold is not None:
            on_fold(i, len(held_list), score)
    return {"mode": "loso", "folds": folds_out}


def run(
    out_path: Path | None,
    cfg: TrainConfig,
    pipe: PipelineConfig,
    spec: FeatureSpec,
    progress: Progress | None = None,
    on_fold: Callable[[int, int, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Train as configured; save the single-split model (``out_path``) with its card."""
    if pipe.mode == "loso":
        assert out_path is not None
        return run_loso(out_path, cfg, pipe, spec, progress, on_fold)
    seqs = make_trials(pipe.n_trials, spec, pipe.seed_base, pipe.trial_duration_s)
    trials = sorted({s.trial for s in seqs})
    summary: dict[str, Any] = {"mode": pipe.mode}
    if pipe.mode in ("kfold", "loto"):
        groups = folds(trials, pipe.k, cfg.seed) if pipe.mode == "kfold" else [[t] for t in trials]
        if pipe.max_folds is not None:
            groups = groups[: pipe.max_folds]
        scores = []
        for i, held in enumerate(groups):
            rest = [t for t in trials if t not in held]
            tr_trials, va_trials = split_trials(rest, pipe.val_fraction, cfg.seed)
            result = train(_select(seqs, tr_trials), _select(seqs, va_trials), cfg, spec, progress)
            score = {
                "held_out_trials": held,
                "epochs": result.epochs,
                **fold_score(result, _select(seqs, held), cfg, spec),
            }
            scores.append(score)
            if on_fold is not None:
                on_fold(i, len(groups), score)
        rs = [s["pearson_r"] for s in scores if s["pearson_r"] is not None]
        summary.update(
            folds=scores,
            mean_pearson_r=float(np.mean(rs)) if rs else None,
            mean_rmse_pct=float(np.mean([s["rmse_pct"] for s in scores])),
        )
        return summary
    tr_trials, va_trials = split_trials(trials, pipe.val_fraction, cfg.seed)
    runs, tried = train_restarts(
        _select(seqs, tr_trials), _select(seqs, va_trials), cfg, spec, pipe.restarts, progress
    )
    (result, run_cfg), members = runs[0], _kept(runs, pipe)
    val_score = fold_score(members, _select(seqs, va_trials), run_cfg, spec)
    card = _card(
        run_cfg,
        pipe,
        spec,
        result,
        tr_trials,
        va_trials,
        val_score,
        "single train/validation split (trial level) with early stopping",
        _synthetic_data_text(pipe) + "; no real recordings",
    )
    _record_restarts(card, cfg, tried)
    _record_members(card, runs, members)
    summary.update(card=card, result=result)
    if out_path is not None:
        save_bundle(out_path, _bundle_arrays(members), card)
        summary["calibration"] = calibrate(out_path, spec, pipe, tr_trials)
    return summary
