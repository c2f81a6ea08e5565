"""A trained network on disk: ``{name}.npz`` (weights + normalisation) and ``{name}.json``
(the model card: architecture, features, training data, seed, metrics).

Loading needs numpy only, so the live phase service never imports torch.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from exolink.errors import ConfigError
from services.phase.features import FeatureSpec
from services.phase.numpy_models import StreamingLSTM, WindowCNN

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
CARD_FORMAT = "exo-phase-model/1"


@dataclass(frozen=True)
class ModelBundle:
    kind: str  # "lstm" or "cnn"
    head: str
    spec: FeatureSpec
    window_frames: int
    weights: dict[str, np.ndarray]
    card: dict[str, Any]

    @property
    def norm_mean(self) -> np.ndarray:
        return self.weights["norm_mean"]

    @property
    def norm_std(self) -> np.ndarray:
        return self.weights["norm_std"]

    def network(self) -> StreamingLSTM | WindowCNN:
        """A fresh NumPy inference network (state reset)."""
        if self.kind == "lstm":
            return StreamingLSTM(self.weights)
        return WindowCNN(self.weights, self.window_frames)


def default_path(kind: str) -> Path:
    return WEIGHTS_DIR / f"{kind}.npz"


def load_bundle(path: str | Path) -> ModelBundle:
    npz = Path(path)
    card_path = npz.with_suffix(".json")
    try:
        card = json.loads(card_path.read_text())
        with np.load(npz, allow_pickle=False) as data:
            weights = {k: data[k] for k in data.files}
    except (OSError, json.JSONDecodeError, ValueError) as exc:
        raise ConfigError(f"cannot load phase model {npz}: {exc}") from exc
    if card.get("format") != CARD_FORMAT:
        raise ConfigError(f"{card_path}: format {card.get('format')!r}, expected {CARD_FORMAT!r}")
    arch = card["architecture"]
    return ModelBundle(kind=arch["model"], head=arch["head"],
                       spec=FeatureSpec.from_dict(card["features"]),
                       window_frames=int(arch.get("window_frames", 0)), weights=weights,
                       card=card)


def save_bundle(path: str | Path, weights: dict[str, np.ndarray], card: dict[str, Any]) -> Path:
    npz = Path(path)
    npz.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(npz, **weights)
    card = {"format": CARD_FORMAT, **card}
    npz.with_suffix(".json").write_text(json.dumps(card, indent=2, allow_nan=False) + "\n")
    return npz
