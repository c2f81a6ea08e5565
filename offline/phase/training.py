"""Training of the phase networks (torch, CPU, deterministic).

Recipe (PAPER-NOTES §4): Adam at lr 0.01, RMSE loss, early stopping on a validation
split, at most 1000 epochs. Two additions, both documented in docs/phase.md: the gradient
norm is clipped at 1 (an LSTM at lr 0.01 otherwise blows up now and then), and the
learning rate is halved when the validation loss stalls, so the last epochs refine the
heel-strike timing that the wrapped-phase Pearson r is so sensitive to.

Loss, ``cossin`` head: RMSE of (cos φ, sin φ) over walking frames + BCE of the standing
logit over every frame. ``phase`` head: RMSE of φ/100 + the same BCE.

* LSTM: trained on chunks of ``chunk_frames`` consecutive frames from zero state; the
  first ``burn_in_frames`` of each chunk are left out of the loss, because the live
  estimator runs the same network streaming from zero state over an unbounded sequence
  and must never be asked to be right before it has seen a stride.
* CNN: trained on every window of ``window_frames`` frames (the estimate is at its last).

Modes: ``single`` (one trial-level train/validation split: what the committed weights
use), ``kfold`` (k = 10 folds over trials; the fold scores are reported, the weights of
the last fold are discarded) and ``loto`` (leave one trial out, trial by trial).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from exolink.errors import ConfigError
from offline.phase.models import PhaseCNN, PhaseLSTM
from offline.phase.training_data import Sequence
from services.phase.features import FeatureSpec

# progress(epoch, train_loss, val_loss, best_val)
Progress = Callable[[int, float, float, float], None]


@dataclass(frozen=True)
class TrainConfig:
    model: str = "lstm"  # "lstm" or "cnn"
    head: str = "cossin"
    lr: float = 0.01
    max_epochs: int = 1000
    patience: int = 20
    lr_patience: int = 6
    batch_size: int = 64
    chunk_frames: int = 600
    burn_in_frames: int = 100
    window_frames: int = 20  # CNN: 200 ms at 100 Hz (10 = 100 ms)
    cnn_batch_size: int = 512
    cnn_batches_per_epoch: int = 200
    stand_weight: float = 0.5
    seed: int = 0
    threads: int = 1
    # Wall-clock cap (None: none). It makes the epoch count machine-dependent, so the card
    # records the epochs run; --max-epochs with that number reproduces the weights exactly.
    max_minutes: float | None = None
    # Fine-tuning: start from this bundle's weights and keep its normalisation (None: a
    # fresh network, normalisation from the training split).
    init_from: str | None = None
    # CNN: also train on start-up windows, as the live ring fills them (its empty slots
    # hold the first frame, numpy_models.WindowCNN): from an anchor every N frames, the
    # windows with 1 … w−1 real frames. 0: full windows only.
    startup_every_frames: int = 0

    def __post_init__(self) -> None:
        if self.model not in ("lstm", "cnn"):
            raise ConfigError(f"model must be 'lstm' or 'cnn', got {self.model!r}")
        if not 1 <= self.max_epochs <= 1000:
            raise ConfigError("max_epochs must be in [1, 1000]")
        if self.burn_in_frames >= self.chunk_frames:
            raise ConfigError("burn_in_frames must be < chunk_frames")


@dataclass
class TrainResult:
    model: nn.Module
    norm_mean: np.ndarray
    norm_std: np.ndarray
    epochs: int
    best_val_loss: float
    train_seconds: float
    history: list[tuple[float, float]] = field(default_factory=list)
    stop_reason: str = "max_epochs"


def normalisation(sequences: list[Sequence]) -> tuple[np.ndarray, np.ndarray]:
    x = np.concatenate([s.features for s in sequences])
    std = x.std(axis=0)
    return x.mean(axis=0), np.where(std > 1e-9, std, 1.0)


def _targets(seq: Sequence, head: str) -> tuple[np.ndarray, np.ndarray]:
    """(phase targets (frames, 2 or 1), standing flag) with zeros where standing."""
    phase = np.nan_to_num(seq.phase_pct, nan=0.0)
    if head == "cossin":
        angle = 2.0 * math.pi * phase / 100.0
        target = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    else:
        target = (phase / 100.0)[:, None]
    return target, (~seq.walking).astype(np.float64)


def _chunks(
    sequences: list[Sequence], cfg: TrainConfig, mean: np.ndarray, std: np.ndarray
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Overlapping chunks so every frame past the first burn-in is scored exactly once."""
    xs, ys, stands, masks = [], [], [], []
    step = cfg.chunk_frames - cfg.burn_in_frames
    for seq in sequences:
        x = (seq.features - mean) / std
        y, stand = _targets(seq, cfg.head)
        n = len(x)
        for start in range(0, max(1, n - cfg.burn_in_frames), step):
            stop = min(start + cfg.chunk_frames, n)
            if stop - start <= cfg.burn_in_frames:
                break
            pad = cfg.chunk_frames - (stop - start)
            mask = np.zeros(cfg.chunk_frames)
            mask[cfg.burn_in_frames : stop - start] = 1.0
            xs.append(np.pad(x[start:stop], ((0, pad), (0, 0))))
            ys.append(np.pad(y[start:stop], ((0, pad), (0, 0))))
            stands.append(np.pad(stand[start:stop], (0, pad)))
            masks.append(mask)

    def t(a: list[np.ndarray]) -> torch.Tensor:
        return torch.tensor(np.stack(a), dtype=torch.float32)

    return t(xs), t(ys), t(stands), t(masks)


def _startup_windows(n: int, w: int, every: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices (k, w) of the start-up windows from anchors every ``every`` frames,
    and each window's target frame: window j of anchor a is the anchor frame repeated
    w−1−j times, then frames a … a+j (the live ring j+1 frames after power-on)."""
    anchors = np.arange(0, n - w, every)[:, None, None]
    j = np.arange(w - 1)[None, :, None]
    k = np.arange(w)[None, None, :]
    frames = anchors + np.maximum(0, k - (w - 1 - j))
    return frames.reshape(-1, w), (anchors + j).reshape(-1)


def _windows(
    sequences: list[Sequence], cfg: TrainConfig, mean: np.ndarray, std: np.ndarray
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    w = cfg.window_frames
    xs, ys, stands = [], [], []
    for seq in sequences:
        x = (seq.features - mean) / std
        y, stand = _targets(seq, cfg.head)
        view = np.lib.stride_tricks.sliding_window_view(x, w, axis=0)  # (n-w+1, C, w)
        xs.append(np.transpose(view, (0, 2, 1)))
        ys.append(y[w - 1 :])
        stands.append(stand[w - 1 :])
        if cfg.startup_every_frames > 0:
            frames, targets = _startup_windows(len(x), w, cfg.startup_every_frames)
            xs.append(x[frames])
            ys.append(y[targets])
            stands.append(stand[targets])
    x_all = torch.tensor(np.concatenate(xs), dtype=torch.float32)
    stand_all = torch.tensor(np.concatenate(stands), dtype=torch.float32)
    return (
        x_all,
        torch.tensor(np.concatenate(ys), dtype=torch.float32),
        stand_all,
        torch.ones_like(stand_all),
    )


def _loss(
    out: torch.Tensor, y: torch.Tensor, stand: torch.Tensor, mask: torch.Tensor, cfg: TrainConfig
) -> torch.Tensor:
    n_phase = y.shape[-1]
    walk = mask * (1.0 - stand)
    sq = ((out[..., :n_phase] - y) ** 2).sum(dim=-1)
    rmse = torch.sqrt((sq * walk).sum() / walk.sum().clamp(min=1.0) + 1e-12)
    bce = nn.functional.binary_cross_entropy_with_logits(out[..., n_phase], stand, reduction="none")
    bce = (bce * mask).sum() / mask.sum().clamp(min=1.0)
    return rmse + cfg.stand_weight * bce


def build_model(cfg: TrainConfig, n_inputs: int) -> nn.Module:
    if cfg.model == "lstm":
        return PhaseLSTM(n_inputs, cfg.head)
    return PhaseCNN(n_inputs, cfg.window_frames, cfg.head)


def set_deterministic(seed: int, threads: int) -> None:
    torch.manual_seed(seed)
    torch.set_num_threads(max(1, min(threads, 2)))
    torch.use_deterministic_algorithms(True)


def train(
    train_seqs: list[Sequence],
    val_seqs: list[Sequence],
    cfg: TrainConfig,
    spec: FeatureSpec,
    progress: Progress | None = None,
) -> TrainResult:
    """Train one network; returns the weights of the best validation epoch."""
    set_deterministic(cfg.seed, cfg.threads)
    started = time.monotonic()
    model = build_model(cfg, len(spec.channels))
    if cfg.init_from is not None:
        from services.phase.model_bundle import load_bundle

        base = load_bundle(cfg.init_from)
        if base.kind != cfg.model or base.spec != spec or base.head != cfg.head:
            raise ConfigError(
                f"{cfg.init_from}: not a {cfg.model}/{cfg.head} model over {spec.input_set}"
            )
        mean, std = base.norm_mean.copy(), base.norm_std.copy()
        model.load_state_dict(
            {k: torch.tensor(v) for k, v in base.weights.items() if not k.startswith("norm_")}
        )
    else:
        mean, std = normalisation(train_seqs)  # training data only
    make = _chunks if cfg.model == "lstm" else _windows
    tr = make(train_seqs, cfg, mean, std)
    va = make(val_seqs, cfg, mean, std)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=cfg.lr_patience)
    gen = torch.Generator().manual_seed(cfg.seed)
    best = math.inf
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    stale = 0
    history: list[tuple[float, float]] = []
    epoch = 0
    for epoch in range(1, cfg.max_epochs + 1):
        model.train()
        n = tr[0].shape[0]
        if cfg.model == "lstm":
            order = torch.randperm(n, generator=gen)
            batches = [order[i : i + cfg.batch_size] for i in range(0, n, cfg.batch_size)]
        else:
            batches = [
                torch.randint(0, n, (cfg.cnn_batch_size,), generator=gen)
                for _ in range(cfg.cnn_batches_per_epoch)
            ]
        total = 0.0
        for idx in batches:
            opt.zero_grad()
            loss = _loss(model(tr[0][idx]), tr[1][idx], tr[2][idx], tr[3][idx], cfg)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            total += float(loss.detach())
        train_loss = total / len(batches)
        model.eval()
        with torch.no_grad():
            val_loss = float(_eval_loss(model, va, cfg))
        history.append((train_loss, val_loss))
        sched.step(val_loss)
        if val_loss < best - 1e-5:
            best, stale = val_loss, 0
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        else:
            stale += 1
        if progress is not None:
            progress(epoch, train_loss, val_loss, best)
        over_time = (
            cfg.max_minutes is not None and time.monotonic() - started > cfg.max_minutes * 60.0
        )
        if stale >= cfg.patience or over_time:
            break
    reason = (
        "early_stopping"
        if stale >= cfg.patience
        else "max_minutes"
        if epoch < cfg.max_epochs
        else "max_epochs"
    )
    model.load_state_dict(best_state)
    model.eval()
    return TrainResult(model, mean, std, epoch, best, time.monotonic() - started, history, reason)


def _eval_loss(model: nn.Module, data: tuple[torch.Tensor, ...], cfg: TrainConfig) -> torch.Tensor:
    x, y, stand, mask = data
    step = 64 if cfg.model == "lstm" else 8192
    outs = [model(x[i : i + step]) for i in range(0, x.shape[0], step)]
    return _loss(torch.cat(outs), y, stand, mask, cfg)


def split_trials(trials: list[int], val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    rng = np.random.default_rng(seed)
    order = [int(t) for t in rng.permutation(trials)]
    n_val = max(1, round(len(order) * val_fraction))
    return sorted(order[n_val:]), sorted(order[:n_val])


def folds(trials: list[int], k: int, seed: int) -> list[list[int]]:
    rng = np.random.default_rng(seed)
    order = [int(t) for t in rng.permutation(trials)]
    return [sorted(order[i::k]) for i in range(k)]


def state_arrays(result: TrainResult) -> dict[str, np.ndarray]:
    arrays = {
        k: v.detach().cpu().numpy().astype(np.float32) for k, v in result.model.state_dict().items()
    }
    arrays["norm_mean"] = result.norm_mean.astype(np.float64)
    arrays["norm_std"] = result.norm_std.astype(np.float64)
    return arrays


def config_dict(cfg: TrainConfig) -> dict[str, object]:
    return asdict(cfg)
