"""Output-lag calibration of a learned estimator, fitted on training data only.

The networks' phase leads the truth slightly around heel strike: on the committed LSTM's
own training trials the live estimator wraps 0.8 samples (1.6 ms) early on average, so
the wrapped-phase Pearson r, which counts a wrap one sample early as a 100 % error, loses
more than the circular RMSE suggests. The live estimator therefore reports the phase of
``output_lag_s`` earlier: ``phase = anchor + rate · (t − t_anchor − lag)``.

``fit_output_lag`` picks the lag (-2 to 4 samples in quarter samples) that maximises the
pooled wrapped Pearson r of the live ``update()`` path over the given recordings. It is
called with training trials only (the card's ``train_trials`` and, for leave-one-subject-
out models, the real files of that fold's training set); never with evaluation seeds or
a held-out recording.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from exolink.metrics import pearson_r
from services.phase.learned_estimator import LearnedPhaseEstimator
from services.phase.model_bundle import ModelBundle

SIDES = ("left", "right")
LAG_GRID_SAMPLES = np.arange(-2.0, 4.01, 0.25)


def _leg_outputs(
    bundle: ModelBundle, arrays: Mapping[str, np.ndarray], side: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(phase at lag 0, phase rate %/s, standing, truth) per input sample."""
    est = LearnedPhaseEstimator(bundle, output_lag_s=0.0)
    t = np.asarray(arrays["t_s"], dtype=np.float64)
    feeds = [
        (
            seg,
            np.asarray(arrays[f"{side}_{seg}_gyro"], dtype=np.float64).tolist(),
            np.asarray(arrays[f"{side}_{seg}_accel"], dtype=np.float64).tolist(),
        )
        for seg in bundle.spec.segments
    ]
    n = len(t)
    phase, rate, stand = np.full(n, np.nan), np.zeros(n), np.ones(n, dtype=bool)
    for i, ti in enumerate(t.tolist()):
        out = None
        for seg, gyro, accel in feeds:
            out = est.update(ti, seg, gyro[i], accel[i])
        if out is not None:
            phase[i], rate[i], stand[i] = out.phase_pct, est.rate_pct_s, out.standing
    walking = np.asarray(arrays[f"{side}_walking"], dtype=bool)
    truth = np.where(walking, np.asarray(arrays[f"{side}_phase_pct"], dtype=np.float64), np.nan)
    return phase, rate, stand, truth


def fit_output_lag(
    bundle: ModelBundle, recordings: Iterable[Mapping[str, np.ndarray]]
) -> dict[str, object]:
    """The lag [s] with the best pooled Pearson r, and r per grid point."""
    legs = [_leg_outputs(bundle, arrays, side) for arrays in recordings for side in SIDES]
    dt = 1.0 / bundle.spec.rate_hz
    scores = []
    for lag in LAG_GRID_SAMPLES:
        est, tru = [], []
        for phase, rate, stand, truth in legs:
            shifted = np.where(stand, phase, (phase - rate * lag * dt) % 100.0)
            ok = np.isfinite(phase)
            est.append(shifted[ok])
            tru.append(truth[ok])
        scores.append(pearson_r(np.concatenate(est), np.concatenate(tru)))
    best = int(np.nanargmax(np.array(scores, dtype=np.float64)))
    return {
        "output_lag_s": float(LAG_GRID_SAMPLES[best] * dt),
        "output_lag_samples": float(LAG_GRID_SAMPLES[best]),
        "pearson_r_at_lag": {
            f"{g:g}": (None if s is None else round(float(s), 5))
            for g, s in zip(LAG_GRID_SAMPLES, scores, strict=True)
        },
        "recordings": len(legs) // 2,
    }
