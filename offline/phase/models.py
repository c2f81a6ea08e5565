"""The paper's two networks in torch (training only; the live path is numpy_models.py).

Output heads (``head``):

* ``"cossin"`` (default): three outputs, (cos φ, sin φ, standing logit). The phase is
  ``atan2(sin, cos)``, so the target is continuous through heel strike: a model that
  regresses φ directly is asked to jump from 100 to 0 between two samples, and a smooth
  network hedges across the jump. The standing logit is trained with BCE on the walking
  flag and gives the stop state.
* ``"phase"``: the paper's variant, two outputs (φ/100, standing logit), RMSE on φ.

Architectures follow PAPER-NOTES §4:

* LSTM: 2 layers, hidden 30 (tanh cell activation), dropout 0.2 after each layer, a fully
  connected output.
* CNN: 2× (Conv1D 128 filters, kernel 2, ReLU, max-pool 2), flatten, FC 50 (ReLU), output.
"""

from __future__ import annotations

import torch
from torch import nn

from exolink.errors import ConfigError

HEADS = {"cossin": 3, "phase": 2}


def head_outputs(head: str) -> int:
    try:
        return HEADS[head]
    except KeyError:
        raise ConfigError(f"unknown output head {head!r}; known: {sorted(HEADS)}") from None


class PhaseLSTM(nn.Module):
    def __init__(
        self,
        n_inputs: int,
        head: str = "cossin",
        hidden: int = 30,
        layers: int = 2,
        dropout: float = 0.2,
    ) -> None:
        super().__init__()
        self.head = head
        self.lstm = nn.LSTM(n_inputs, hidden, num_layers=layers, dropout=dropout, batch_first=True)
        self.out_dropout = nn.Dropout(dropout)
        self.fc = nn.Linear(hidden, head_outputs(head))

    def forward(
        self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None = None
    ) -> torch.Tensor:
        """x: (batch, time, inputs) → (batch, time, outputs)."""
        y, _ = self.lstm(x, state)
        return self.fc(self.out_dropout(y))


class PhaseCNN(nn.Module):
    def __init__(
        self, n_inputs: int, window: int, head: str = "cossin", filters: int = 128, hidden: int = 50
    ) -> None:
        super().__init__()
        self.head = head
        self.window = window
        self.conv1 = nn.Conv1d(n_inputs, filters, kernel_size=2)
        self.conv2 = nn.Conv1d(filters, filters, kernel_size=2)
        self.pool = nn.MaxPool1d(2)
        length = ((window - 1) // 2 - 1) // 2
        if length < 1:
            raise ConfigError(f"CNN window of {window} frames is too short (need >= 7)")
        self.flat = filters * length
        self.fc1 = nn.Linear(self.flat, hidden)
        self.fc2 = nn.Linear(hidden, head_outputs(head))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (batch, window, inputs) → (batch, outputs), the estimate at the last frame."""
        z = x.transpose(1, 2)
        z = self.pool(torch.relu(self.conv1(z)))
        z = self.pool(torch.relu(self.conv2(z)))
        z = torch.relu(self.fc1(z.flatten(1)))
        return self.fc2(z)
