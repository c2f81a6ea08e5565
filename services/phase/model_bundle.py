"""A trained network on disk: ``{name}.npz`` (weights + normalisation) and ``{name}.json``
(the model card: architecture, features, training data, seed, metrics).

Loading needs numpy only, so the live phase service never imports torch.

An ensemble bundle (``exo phase train --restarts K --ensemble``) holds member 0 under the
torch names and member k under ``member{k}.{name}``; one normalisation serves them all.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from exolink.errors import ConfigError
from services.phase.features import FeatureSpec
from services.phase.numpy_models import StreamingLSTM, WindowCNN, merge_lstm_members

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

    @property
    def members(self) -> list[dict[str, np.ndarray]]:
        """Each member's network arrays (one for an ordinary bundle), best first."""
        first = {
            k: v
            for k, v in self.weights.items()
            if not k.startswith("member") and not k.startswith("norm_")
        }
        count = 1 + len({k.split(".", 1)[0] for k in self.weights if k.startswith("member")})
        out = [first]
        for k in range(1, count):
            prefix = f"member{k}."
            out.append(
                {
                    name[len(prefix) :]: v
                    for name, v in self.weights.items()
                    if name.startswith(prefix)
                }
            )
            if set(out[-1]) != set(first):
                raise ConfigError(f"ensemble member {k} does not match member 0's arrays")
        return out

    def first(self, count: int) -> ModelBundle:
        """The same bundle with its first ``count`` members only (same normalisation and
        card; the card's output lag was fitted for the whole ensemble)."""
        members = self.members
        if not 1 <= count <= len(members):
            raise ConfigError(f"model has {len(members)} member(s); cannot use {count}")
        arrays = {"norm_mean": self.norm_mean, "norm_std": self.norm_std, **members[0]}
        for k in range(1, count):
            arrays.update({f"member{k}.{name}": v for name, v in members[k].items()})
        return ModelBundle(self.kind, self.head, self.spec, self.window_frames, arrays, self.card)

    def network(self) -> StreamingLSTM | WindowCNN:
        """A fresh NumPy inference network (state reset); an ensemble runs as one."""
        members = self.members
        if self.kind == "lstm":
            return StreamingLSTM(members[0] if len(members) == 1 else merge_lstm_members(members))
        return WindowCNN(members, self.window_frames)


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
    return ModelBundle(
        kind=arch["model"],
        head=arch["head"],
        spec=FeatureSpec.from_dict(card["features"]),
        window_frames=int(arch.get("window_frames", 0)),
        weights=weights,
        card=card,
    )


def save_bundle(path: str | Path, weights: dict[str, np.ndarray], card: dict[str, Any]) -> Path:
    npz = Path(path)
    npz.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(npz, **weights)
    card = {"format": CARD_FORMAT, **card}
    npz.with_suffix(".json").write_text(json.dumps(card, indent=2, allow_nan=False) + "\n")
    return npz
