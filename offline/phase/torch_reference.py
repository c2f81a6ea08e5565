"""Torch forward passes over whole feature sequences: the reference the NumPy path must
equal, and the fast frame-level scorer for k-fold / LOTO folds."""

from __future__ import annotations

import math

import numpy as np
import torch

from offline.phase.models import PhaseCNN, PhaseLSTM
from offline.phase.training import TrainConfig, TrainResult


def raw_outputs(model: torch.nn.Module, x: np.ndarray) -> np.ndarray:
    """Normalised frames (frames, channels) → head outputs (frames, outputs).

    The LSTM runs over the sequence from zero state; the CNN over windows ending at every
    frame, the first frame repeated before it (as ``WindowCNN`` does at start-up).
    """
    model.eval()
    with torch.no_grad():
        xt = torch.tensor(x, dtype=torch.float32)
        if isinstance(model, PhaseLSTM):
            return model(xt[None])[0].numpy().astype(np.float64)
        assert isinstance(model, PhaseCNN)
        w = model.window
        padded = torch.cat([xt[:1].expand(w - 1, -1), xt])
        windows = padded.unfold(0, w, 1).transpose(1, 2)  # (frames, w, channels)
        return model(windows).numpy().astype(np.float64)


def decode(head: str, out: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(phase % (frames,), standing probability (frames,))."""
    if head == "cossin":
        phase = (np.arctan2(out[:, 1], out[:, 0]) / (2.0 * math.pi) % 1.0) * 100.0
        logit = out[:, 2]
    else:
        phase = (out[:, 0] % 1.0) * 100.0
        logit = out[:, 1]
    return np.where(phase >= 100.0, 0.0, phase), 1.0 / (1.0 + np.exp(-logit))


def predict_sequence(
    result: TrainResult, features: np.ndarray, cfg: TrainConfig
) -> tuple[np.ndarray, np.ndarray]:
    x = (features - result.norm_mean) / result.norm_std
    return decode(cfg.head, raw_outputs(result.model, x))


def predict_ensemble(
    members: list[TrainResult], features: np.ndarray, cfg: TrainConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The members' raw outputs averaged, then decoded (numpy_models.EnsembleNetwork)."""
    outs = [raw_outputs(m.model, (features - m.norm_mean) / m.norm_std) for m in members]
    return decode(cfg.head, np.mean(outs, axis=0))
