"""NumPy inference for the trained networks: the live path, with no torch import.

* :class:`StreamingLSTM` runs one LSTM step per feature frame and carries (h, c): the cost
  per frame is two small mat-vecs per layer, independent of how much history the state
  summarises. It equals ``PhaseLSTM`` run over the same sequence (tested within 1e-5).
* :class:`WindowCNN` keeps the last ``window`` frames in a ring and evaluates the CNN over
  them at every frame (the model is small: about 0.3 M multiply-adds per frame).

Weights come from a ``.npz`` holding the torch ``state_dict`` arrays plus the input
normalisation (``norm_mean``, ``norm_std``, from training data only).

An ensemble of K members (several trainings of one architecture on one normalisation)
outputs the mean of the members' raw head outputs. It runs as one network, not K: K LSTMs
are exactly one LSTM of K·H units whose weights are block-diagonal per member
(:func:`merge_lstm_members`), and the K CNNs share the first convolution's input and run
their later layers as one batched matmul. Python call overhead, not arithmetic, is what a
step costs here, so a 3-member ensemble costs far less than three networks.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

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


def merge_lstm_members(
    members: Sequence[Mapping[str, np.ndarray]], layers: int = 2
) -> dict[str, np.ndarray]:
    """K LSTMs (hidden H each, same input) → the weights of one LSTM with K·H units whose
    output is the mean of theirs.

    Rows are gate-major (all members' i, then f, g, o), so the merged network's gate slices
    are those of an ordinary LSTM; each member's recurrent and deeper-layer weights sit in
    its own diagonal block, and the head averages the members' heads."""
    k_members = len(members)
    hidden = np.asarray(members[0]["lstm.weight_hh_l0"]).shape[1]
    big = k_members * hidden
    merged: dict[str, np.ndarray] = {}
    for layer in range(layers):
        n_in = np.asarray(members[0][f"lstm.weight_ih_l{layer}"]).shape[1]
        w_ih = np.zeros((4 * big, n_in if layer == 0 else big))
        w_hh = np.zeros((4 * big, big))
        b_ih, b_hh = np.zeros(4 * big), np.zeros(4 * big)
        for k, m in enumerate(members):
            cols = slice(k * hidden, (k + 1) * hidden)
            for gate in range(4):
                rows = slice(gate * big + k * hidden, gate * big + (k + 1) * hidden)
                src = slice(gate * hidden, (gate + 1) * hidden)
                wi = np.asarray(m[f"lstm.weight_ih_l{layer}"], dtype=np.float64)[src]
                if layer == 0:
                    w_ih[rows] = wi
                else:
                    w_ih[rows, cols] = wi
                w_hh[rows, cols] = np.asarray(m[f"lstm.weight_hh_l{layer}"], dtype=np.float64)[src]
                b_ih[rows] = np.asarray(m[f"lstm.bias_ih_l{layer}"], dtype=np.float64)[src]
                b_hh[rows] = np.asarray(m[f"lstm.bias_hh_l{layer}"], dtype=np.float64)[src]
        merged.update(
            {
                f"lstm.weight_ih_l{layer}": w_ih,
                f"lstm.weight_hh_l{layer}": w_hh,
                f"lstm.bias_ih_l{layer}": b_ih,
                f"lstm.bias_hh_l{layer}": b_hh,
            }
        )
    merged["fc.weight"] = (
        np.concatenate([np.asarray(m["fc.weight"], dtype=np.float64) for m in members], axis=1)
        / k_members
    )
    merged["fc.bias"] = np.mean(
        [np.asarray(m["fc.bias"], dtype=np.float64) for m in members], axis=0
    )
    return merged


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
            self._b.append(
                np.asarray(weights[f"lstm.bias_ih_l{k}"], dtype=np.float64)
                + np.asarray(weights[f"lstm.bias_hh_l{k}"], dtype=np.float64)
            )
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
            g = np.tanh(gates[2 * h : 3 * h])
            c = act[h : 2 * h] * self._c[k] + act[:h] * g
            o = act[3 * h :]
            self._c[k] = c
            hk = o * np.tanh(c)
            z[z.size - h :] = hk
            inp = hk
        return self._fc_w @ inp + self._fc_b


class WindowCNN:
    """The CNN over a ring of the last ``window`` frames.

    Before the window is full, the first frame fills the slots before it, as if the leg
    had held that pose: a still-then-moving window is what the network has seen at every
    gait initiation in training, while zeros (the normalised mean, a pose of no leg)
    were never in its input. On the default CNN's own training trials this raised the
    live path's pooled r from 0.9856 to 0.9874 (docs/phase.md, "Start-up").

    ``weights`` is one network's arrays or a sequence of several (an ensemble: the mean of
    their outputs)."""

    def __init__(
        self, weights: Mapping[str, np.ndarray] | Sequence[Mapping[str, np.ndarray]], window: int
    ) -> None:
        members = [weights] if isinstance(weights, Mapping) else list(weights)
        self.window = window

        def stack(name: str) -> np.ndarray:
            return np.stack([np.asarray(m[name], dtype=np.float64) for m in members])

        c1w = stack("conv1.weight")  # (K, F, C, 2)
        self.members = c1w.shape[0]
        filters = c1w.shape[1]
        if c1w.shape[3] != 2 or stack("conv2.weight").shape[3] != 2:
            raise ConfigError("WindowCNN supports kernel size 2 only")
        # The first layer sees the same window in every member: one matmul over all their
        # filters, (C, K·F) per kernel tap.
        self._c1w = [
            c1w[:, :, :, tap].reshape(self.members * filters, -1).T.copy() for tap in (0, 1)
        ]
        self._c1b = stack("conv1.bias").reshape(-1)
        c2w = stack("conv2.weight")  # (K, F2, F, 2)
        self._c2w = [
            np.ascontiguousarray(c2w[:, :, :, tap].transpose(0, 2, 1)) for tap in (0, 1)
        ]  # (K, F, F2)
        self._c2b = stack("conv2.bias")[:, None, :]
        self._f1w = np.ascontiguousarray(stack("fc1.weight").transpose(0, 2, 1))
        self._f1b = stack("fc1.bias")[:, None, :]
        self._f2w = np.ascontiguousarray(stack("fc2.weight").transpose(0, 2, 1))
        self._f2b = stack("fc2.bias")[:, None, :]
        self._filters = filters
        self.n_inputs = c1w.shape[2]
        self.reset()

    def reset(self) -> None:
        self._buf = np.zeros((self.window, self.n_inputs))
        self._empty = True

    @staticmethod
    def _relu_pool(y: np.ndarray) -> np.ndarray:
        """(K, L, F) → ReLU, max-pool 2 along L (floor) → (K, ⌊L/2⌋, F)."""
        y = np.maximum(y, 0.0)
        m = (y.shape[1] // 2) * 2
        return y[:, :m].reshape(y.shape[0], m // 2, 2, -1).max(axis=2)

    def forward(self, window: np.ndarray) -> np.ndarray:
        """window: (window, inputs) normalised frames, oldest first → head output."""
        k = self.members
        y = window[:-1] @ self._c1w[0] + window[1:] @ self._c1w[1] + self._c1b  # (L-1, K·F)
        z = self._relu_pool(y.reshape(y.shape[0], k, self._filters).transpose(1, 0, 2))
        y = z[:, :-1] @ self._c2w[0] + z[:, 1:] @ self._c2w[1] + self._c2b
        z = self._relu_pool(y)
        flat = z.transpose(0, 2, 1).reshape(k, 1, -1)  # torch flattens channel-major
        hidden = np.maximum(flat @ self._f1w + self._f1b, 0.0)
        out = hidden @ self._f2w + self._f2b  # (K, 1, outputs)
        return out[0, 0] if k == 1 else out[:, 0].mean(axis=0)

    def push(self, x: np.ndarray) -> None:
        """Take a frame into the window without evaluating the network."""
        if self._empty:
            self._buf[:] = x
            self._empty = False
        else:
            self._buf[:-1] = self._buf[1:]
            self._buf[-1] = x

    def current(self) -> np.ndarray:
        """The network over the window as it stands (after :meth:`push`)."""
        return self.forward(self._buf)

    def step(self, x: np.ndarray) -> np.ndarray:
        self.push(x)
        return self.forward(self._buf)
