"""One command's worth of training: trials → split/folds → network → bundle + model card."""

from __future__ import annotations

import platform
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from services.phase.features import FeatureSpec
from services.phase.model_bundle import save_bundle
from services.phase.training import (
    Progress,
    TrainConfig,
    TrainResult,
    config_dict,
    folds,
    split_trials,
    state_arrays,
    train,
)
from services.phase.training_data import DEFAULT_SEED_BASE, Sequence, make_trials


@dataclass(frozen=True)
class PipelineConfig:
    n_trials: int = 60
    trial_duration_s: float = 30.0
    seed_base: int = DEFAULT_SEED_BASE
    val_fraction: float = 0.1
    mode: str = "single"  # "single", "kfold", "loto"
    k: int = 10
    max_folds: int | None = None  # loto/kfold: stop after this many folds (time budget)


def _select(seqs: list[Sequence], trials: list[int]) -> list[Sequence]:
    keep = set(trials)
    return [s for s in seqs if s.trial in keep]


def fold_score(result: TrainResult, seqs: list[Sequence], cfg: TrainConfig,
               spec: FeatureSpec) -> dict[str, float | None]:
    """Pearson r / circular RMSE of the torch model on held-out sequences (frame level)."""
    from exolink.metrics import circular_rmse_pct, pearson_r
    from services.phase.torch_reference import predict_sequence

    est, tru = [], []
    for s in seqs:
        phase, _ = predict_sequence(result, s.features, cfg)
        walking = s.walking.copy()
        walking[: cfg.burn_in_frames] = False
        est.append(phase[walking])
        tru.append(s.phase_pct[walking])
    e, t = np.concatenate(est), np.concatenate(tru)
    return {"pearson_r": pearson_r(e, t), "rmse_pct": circular_rmse_pct(e, t)}


def run(out_path: Path | None, cfg: TrainConfig, pipe: PipelineConfig, spec: FeatureSpec,
        progress: Progress | None = None,
        on_fold: Callable[[int, int, dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Train as configured; save the single-split model (``out_path``) with its card."""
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
            score = {"held_out_trials": held, "epochs": result.epochs,
                     **fold_score(result, _select(seqs, held), cfg, spec)}
            scores.append(score)
            if on_fold is not None:
                on_fold(i, len(groups), score)
        rs = [s["pearson_r"] for s in scores if s["pearson_r"] is not None]
        summary.update(folds=scores, mean_pearson_r=float(np.mean(rs)) if rs else None,
                       mean_rmse_pct=float(np.mean([s["rmse_pct"] for s in scores])))
        return summary
    tr_trials, va_trials = split_trials(trials, pipe.val_fraction, cfg.seed)
    result = train(_select(seqs, tr_trials), _select(seqs, va_trials), cfg, spec, progress)
    val_score = fold_score(result, _select(seqs, va_trials), cfg, spec)
    card = {
        "architecture": {"model": cfg.model, "head": cfg.head,
                         "window_frames": cfg.window_frames if cfg.model == "cnn" else 0},
        "features": spec.to_dict(),
        "channels": list(spec.channels),
        "training": {
            **config_dict(cfg),
            "mode": "single train/validation split (trial level) with early stopping",
            "data": (f"{pipe.n_trials} augmented synthetic trials of "
                     f"{pipe.trial_duration_s:g} s from "
                     "services.phase.training_data.random_scenario (children to adults, "
                     "0.3-2.0 m/s, normal and crouch gait, abrupt stops, speed changes), "
                     f"scenario seeds {pipe.seed_base}..{pipe.seed_base + pipe.n_trials - 1}; "
                     "no real recordings"),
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
    summary.update(card=card, result=result)
    if out_path is not None:
        save_bundle(out_path, state_arrays(result), card)
    return summary
