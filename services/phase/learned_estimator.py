"""The LSTM / CNN as a live leg estimator (pure: time comes in with each sample).

1. **Frames.** Thigh and shank arrive as separate messages with equal timestamps; a
   :class:`FrameAssembler` emits one frame when every required segment of one instant is
   in. A segment missing at an instant (dropout) drops that frame; a non-finite reading
   gives the held phase with confidence 0.
2. **Features and network** run at the model's rate (100 Hz: every 2nd frame at 200 Hz IMUs): one
   streaming LSTM step with carried state, or one CNN pass over its window.
3. **Per sample** the phase is the last network phase advanced at the current phase rate
   (an average of the network's own phase increments), so every input sample gets an
   estimate and the heel-strike wrap lands between network steps, where it belongs.
4. **Stop state** is the standing head (probability > 0.5); while standing the last walking
   phase is held and confidence is 0, so the torque service fades assistance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from services.phase.features import StreamingFeatures
from services.phase.model_bundle import ModelBundle, default_path, load_bundle
from services.phase.numpy_models import decode_head
from services.phase.oscillator import PhaseOutput

# Bounds on the phase rate used between network steps: 0.2–4 s strides.
_MIN_RATE_PCT_S = 25.0
_MAX_RATE_PCT_S = 500.0
_RATE_SMOOTHING = 0.2
_STAND_ENTER = 0.5
_STAND_LEAVE = 0.5


class FrameAssembler:
    """Collects one reading per segment at one timestamp.

    The segments are separate subscriptions (own threads), so the thigh of t+k may arrive
    before the shank of t. Up to ``max_pending`` instants (1.25 s at 200 Hz) wait for
    their other segments; an instant still incomplete when it falls out of that window,
    or older than the last frame emitted, is dropped (counted in ``dropped``), so frames
    always come out in time order.
    """

    def __init__(self, segments: Sequence[str], max_pending: int = 250) -> None:
        self.segments = tuple(segments)
        self._max_pending = max_pending
        self._pending: dict[int, dict[str, tuple[Sequence[float], Sequence[float]]]] = {}
        self._last_emitted: int | None = None
        self.dropped = 0

    def add(
        self, t_s: float, segment: str, gyro: Sequence[float], accel: Sequence[float]
    ) -> dict[str, tuple[Sequence[float], Sequence[float]]] | None:
        if segment not in self.segments:
            return None
        key = round(t_s * 1e6)  # equal timestamps, whatever the float formatting
        if self._last_emitted is not None and key <= self._last_emitted:
            self.dropped += 1
            return None
        parts = self._pending.setdefault(key, {})
        parts[segment] = (gyro, accel)
        if len(parts) < len(self.segments):
            while len(self._pending) > self._max_pending:
                del self._pending[min(self._pending)]
                self.dropped += 1
            return None
        del self._pending[key]
        for older in [k for k in self._pending if k < key]:
            del self._pending[older]  # its other segment will not come any more
            self.dropped += 1
        self._last_emitted = key
        return parts

    def whole(
        self, t_s: float, readings: dict[str, tuple[Sequence[float], Sequence[float]]]
    ) -> dict[str, tuple[Sequence[float], Sequence[float]]] | None:
        """A complete instant given at once: ``add`` of each segment in turn, in one step
        (the same frame out, order and drop counts)."""
        key = round(t_s * 1e6)
        if self._last_emitted is not None and key <= self._last_emitted:
            self.dropped += len(self.segments)  # as ``add`` counts each segment
            return None
        frame = {segment: readings[segment] for segment in self.segments}
        if self._pending:
            partial = self._pending.pop(key, None)
            if partial is not None:
                frame = {**partial, **frame}
            for older in [k for k in self._pending if k < key]:
                del self._pending[older]
                self.dropped += 1
        self._last_emitted = key
        return frame


def _finite(frame: dict[str, tuple[Sequence[float], Sequence[float]]]) -> bool:
    # A sum is finite exactly when every term is (NaN and ±inf propagate; readings are
    # far below the float range, so no finite sum overflows).
    return all(math.isfinite(sum(g) + sum(a)) for g, a in frame.values())


class LearnedPhaseEstimator:
    """LegPhaseEstimator over a trained LSTM or CNN bundle."""

    def __init__(
        self,
        bundle: ModelBundle,
        output_lag_s: float | None = None,
        imu_rate_hz: float | None = None,
    ) -> None:
        """``imu_rate_hz``: the rate the samples come at, when it is not the one the
        model was trained from (the features are then built for it: FeatureSpec.at_input_rate)."""
        self.bundle = bundle
        # Reported phase = the network's phase extrapolated to t − lag (calibration.py;
        # fitted on training data and stored in the model card, 0 for older cards).
        self.output_lag_s = (
            float(bundle.card.get("calibration", {}).get("output_lag_s", 0.0))
            if output_lag_s is None
            else float(output_lag_s)
        )
        self.required_segments = bundle.spec.segments
        self._assembler = FrameAssembler(self.required_segments)
        spec = bundle.spec if imu_rate_hz is None else bundle.spec.at_input_rate(imu_rate_hz)
        self._features = StreamingFeatures(spec)
        self._net = bundle.network()
        self._mean = bundle.norm_mean
        self._inv_std = 1.0 / bundle.norm_std
        self._warmup_steps = max(1, round(bundle.spec.model_rate_hz))  # one second
        self._steps = 0
        self._anchor_t = 0.0
        self._anchor_phase = 0.0
        self._rate_pct_s = 100.0
        self._last_net_phase: float | None = None
        self._standing = True
        self._confidence = 0.0
        self._phase = 0.0
        self.rejected = 0
        # A window network (the CNN) can stand by: it takes every frame into its window
        # but is not evaluated until woken (the shank fallback, sensor_fallback.py).
        self.can_idle = hasattr(self._net, "push")
        self._idle = False
        self._last_row_t = 0.0

    @classmethod
    def from_path(cls, path: str | Path) -> LearnedPhaseEstimator:
        return cls(load_bundle(path))

    @property
    def rate_pct_s(self) -> float:
        """The phase rate used between network steps."""
        return self._rate_pct_s

    def _held(self) -> PhaseOutput:
        return PhaseOutput(self._phase, self._standing, 0.0)

    def update(
        self, t_s: float, segment: str, gyro: Sequence[float], accel: Sequence[float]
    ) -> PhaseOutput | None:
        frame = self._assembler.add(t_s, segment, gyro, accel)
        if frame is None:
            return None
        return self._fold(t_s, frame)

    def update_frame(
        self, t_s: float, readings: dict[str, tuple[Sequence[float], Sequence[float]]]
    ) -> PhaseOutput | None:
        """Every required segment of one instant at once (an IMU frame): what ``update``
        per segment returns for its last one, without the assembler's bookkeeping."""
        frame = self._assembler.whole(t_s, readings)
        if frame is None:
            return None
        return self._fold(t_s, frame)

    def _fold(
        self, t_s: float, frame: dict[str, tuple[Sequence[float], Sequence[float]]]
    ) -> PhaseOutput:
        if not _finite(frame):
            # A corrupt reading must not enter the filter or the network state.
            self.rejected += 1
            return self._held()
        row = self._features.update(frame)
        if row is not None:
            self._network_step(t_s, row)
        if self._standing:
            return PhaseOutput(self._phase, True, 0.0)
        phase = (
            self._anchor_phase + self._rate_pct_s * (t_s - self._anchor_t - self.output_lag_s)
        ) % 100.0
        if phase >= 100.0:
            phase = 0.0
        self._phase = phase
        return PhaseOutput(phase, False, self._confidence)

    def idle(self) -> None:
        """Stand by: keep the window filled, skip the network (``can_idle`` only)."""
        if not self.can_idle:
            raise TypeError("a recurrent network cannot stand by: it must see every step")
        self._idle = True

    def wake(self, rate_pct_s: float, standing: bool) -> None:
        """Evaluate the network on the window as it stands and estimate from now on.
        The phase rate and the stop state, which only network steps update, start from
        those of the estimator that ran meanwhile."""
        if not self._idle:
            return
        self._idle = False
        self._rate_pct_s = min(max(rate_pct_s, _MIN_RATE_PCT_S), _MAX_RATE_PCT_S)
        self._standing = standing
        self._steps = max(self._steps, self._warmup_steps)  # its window is full
        self._last_net_phase = None
        self._decode(self._last_row_t, self._net.current())  # type: ignore[union-attr]

    def _network_step(self, t_s: float, row: np.ndarray) -> None:
        x = (row - self._mean) * self._inv_std
        self._last_row_t = t_s
        if self._idle:
            self._net.push(x)  # type: ignore[union-attr]
            return
        self._decode(t_s, self._net.step(x))

    def _decode(self, t_s: float, out: np.ndarray) -> None:
        phase, p_stand, magnitude = decode_head(self.bundle.head, out)
        self._steps += 1
        if self._standing:
            self._standing = p_stand >= _STAND_LEAVE
        else:
            self._standing = p_stand > _STAND_ENTER
        if self._last_net_phase is not None and not self._standing:
            step_pct = (phase - self._last_net_phase + 50.0) % 100.0 - 50.0
            rate = step_pct * self.bundle.spec.model_rate_hz
            if _MIN_RATE_PCT_S <= rate <= _MAX_RATE_PCT_S:
                self._rate_pct_s += _RATE_SMOOTHING * (rate - self._rate_pct_s)
        self._last_net_phase = phase
        self._anchor_t = t_s
        self._anchor_phase = phase
        confidence = (1.0 - p_stand) * min(1.0, magnitude)
        if self._steps < self._warmup_steps:
            confidence *= 0.5
        self._confidence = min(max(confidence, 0.0), 1.0)
        if self._standing:
            self._confidence = 0.0
        else:
            self._phase = phase


def _load(kind: str, path: str | Path | None, members: int | None) -> ModelBundle:
    bundle = load_bundle(path if path is not None else default_path(kind))
    return bundle if members is None else bundle.first(members)


class _CommittedModel(LearnedPhaseEstimator):
    """A learned estimator over the committed bundle of its ``KIND`` unless a path is given."""

    KIND: str

    def __init__(
        self,
        path: str | Path | None = None,
        members: int | None = None,
        imu_rate_hz: float | None = None,
    ) -> None:
        super().__init__(_load(self.KIND, path, members), imu_rate_hz=imu_rate_hz)


class LstmEstimator(_CommittedModel):
    """The committed LSTM (services/phase/weights/lstm.npz) unless a path is given."""

    KIND = "lstm"


class CnnEstimator(_CommittedModel):
    """The committed CNN (services/phase/weights/cnn.npz) unless a path is given."""

    KIND = "cnn"


class LstmThighEstimator(_CommittedModel):
    """The committed thigh-only LSTM (services/phase/weights/lstm_thigh.npz)."""

    KIND = "lstm_thigh"


class CnnThighEstimator(_CommittedModel):
    """The committed thigh-only CNN (services/phase/weights/cnn_thigh.npz)."""

    KIND = "cnn_thigh"
