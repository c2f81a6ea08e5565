"""NumPy inference for the trained networks: the live path, with no torch import.

* :class:`StreamingLSTM` runs one LSTM step per feature frame and carries (h, c): the cost
  per frame is two small mat-vecs per layer, independent of how much history the state
  summarises. It equals ``PhaseLSTM`` run over the same sequence (tested within 1e-5).
* :class:`WindowCNN` keeps the last ``window`` frames in a ring and evaluates the CNN over
  them at every frame (the model is small: about 0.3 M multiply-adds per frame).

Weights come from a ``.npz`` holding the torch ``state_dict`` arrays plus the input
normalisation (``norm_mean``, ``norm_std``, from training data only).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from exolink.errors import ConfigError


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def decode_head(head: str, out: np.ndarray) -> tuple[float, float, float]:
    """Network output → (phase % in [0, 100), standing probability, phase-head magnitude)."""
    if head == "cossin":
        c, s, logit = float(out[0]), float(out[1]), float(out[2])
        phase = (math.atan2(s, c) / (2.0 * math.pi) % 1.0) * 100.0
        magnitude = math.hypot(c, s)
    else:
        phase = (float(out[0]) % 1.0) * 100.0
        logit = float(out[1])
        magnitude = 1.0
    if phase >= 100.0:  # float rounding of a tiny negative angle
        phase = 0.0
    return phase, 1.0 / (1.0 + math.exp(-logit)), magnitude


class StreamingLSTM:
    """Stateful LSTM (torch gate order i, f, g, o) plus the linear head."""

    def __init__(self, weights: Mapping[str, np.ndarray], layers: int = 2) -> None:
        self._w: list[np.ndarray] = []
        self._b: list[np.ndarray] = []
        for k in range(layers):
            w_ih = np.asarray(weights[f"lstm.weight_ih_l{k}"], dtype=np.float64)
            w_hh = np.asarray(weights[f"lstm.weight_hh_l{k}"], dtype=np.float64)
            # One mat-vec on [x, h] instead of two: half the numpy call overhead.
            self._w.append(np.ascontiguousarray(np.concatenate([w_ih, w_hh], axis=1)))
            self._b.append(np.asarray(weights[f"lstm.bias_ih_l{k}"], dtype=np.float64)
                           + np.asarray(weights[f"lstm.bias_hh_l{k}"], dtype=np.float64))
        self.hidden = self._w[0].shape[0] // 4
        self.n_inputs = self._w[0].shape[1] - self.hidden
        self._fc_w = np.asarray(weights["fc.weight"], dtype=np.float64)
        self._fc_b = np.asarray(weights["fc.bias"], dtype=np.float64)
        self.reset()

    def reset(self) -> None:
        h = self.hidden
        self._z = [np.zeros(w.shape[1]) for w in self._w]  # [x, h] input buffer per layer
        self._c = [np.zeros(h) for _ in self._w]

    def step(self, x: np.ndarray) -> np.ndarray:
        """One normalised frame → head output; advances the state."""
        h = self.hidden
        inp = x
        for k, (w, b) in enumerate(zip(self._w, self._b, strict=True)):
            z = self._z[k]
            z[: z.size - h] = inp
            gates = w @ z + b
            # One sigmoid over all four gates (the g slice is replaced by its tanh):
            # fewer numpy calls is what makes a 30-unit step fast.
            act = _sigmoid(gates)
            g = np.tanh(gates[2 * h:3 * h])
            c = act[h:2 * h] * self._c[k] + act[:h] * g
            o = act[3 * h:]
            self._c[k] = c
            hk = o * np.tanh(c)
            z[z.size - h:] = hk
            inp = hk
        return self._fc_w @ inp + self._fc_b


class WindowCNN:
    """The CNN over a ring of the last ``window`` frames (zeros before the first)."""

    def __init__(self, weights: Mapping[str, np.ndarray], window: int) -> None:
        self.window = window
        self._c1w = np.asarray(weights["conv1.weight"], dtype=np.float64)  # (F, C, 2)
        self._c1b = np.asarray(weights["conv1.bias"], dtype=np.float64)
        self._c2w = np.asarray(weights["conv2.weight"], dtype=np.float64)
        self._c2b = np.asarray(weights["conv2.bias"], dtype=np.float64)
        self._f1w = np.asarray(weights["fc1.weight"], dtype=np.float64)
        self._f1b = np.asarray(weights["fc1.bias"], dtype=np.float64)
        self._f2w = np.asarray(weights["fc2.weight"], dtype=np.float64)
        self._f2b = np.asarray(weights["fc2.bias"], dtype=np.float64)
        if self._c1w.shape[2] != 2 or self._c2w.shape[2] != 2:
            raise ConfigError("WindowCNN supports kernel size 2 only")
        self.n_inputs = self._c1w.shape[1]
        self.reset()

    def reset(self) -> None:
        self._buf = np.zeros((self.window, self.n_inputs))
        self._filled = 0

    @staticmethod
    def _conv_relu_pool(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
        """x: (L, C); kernel-2 valid conv, ReLU, max-pool 2 (floor) → (⌊(L−1)/2⌋, F)."""
        y = x[:-1] @ w[:, :, 0].T + x[1:] @ w[:, :, 1].T + b
        y = np.maximum(y, 0.0)
        m = (y.shape[0] // 2) * 2
        return y[:m].reshape(m // 2, 2, -1).max(axis=1)

    def forward(self, window: np.ndarray) -> np.ndarray:
        """window: (window, inputs) normalised frames, oldest first → head output."""
        z = self._conv_relu_pool(window, self._c1w, self._c1b)
        z = self._conv_relu_pool(z, self._c2w, self._c2b)
        flat = z.T.reshape(-1)  # torch flattens (channels, length) channel-major
        hidden = np.maximum(self._f1w @ flat + self._f1b, 0.0)
        return self._f2w @ hidden + self._f2b

    def step(self, x: np.ndarray) -> np.ndarray:
        self._buf[:-1] = self._buf[1:]
        self._buf[-1] = x
        return self.forward(self._buf)
