"""Estimator registry: name → lazily imported factory.

Every estimator folds in IMU samples of one leg and returns a :class:`PhaseOutput`.
A name whose module fails to import (e.g. torch missing) raises a clear
:class:`ConfigError` instead of a bare ImportError deep inside a node.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from typing import Protocol

from exolink.config import PhaseConfig
from exolink.errors import ConfigError
from exolink.messages import PhaseSource
from services.phase.oscillator import PhaseOutput


class LegPhaseEstimator(Protocol):
    """Consumes one leg's IMU samples in time order."""

    required_segments: tuple[str, ...]

    def update(
        self, t_s: float, segment: str, gyro: Sequence[float], accel: Sequence[float]
    ) -> PhaseOutput | None:
        """Fold in one sample; return an estimate when this sample completes one."""
        ...


REGISTRY: dict[str, tuple[str, str]] = {
    "oscillator": ("services.phase.oscillator_estimator", "OscillatorEstimator"),
    "stride_timer": ("services.phase.stride_timer", "StrideTimerEstimator"),
    "lstm": ("services.phase.learned_estimator", "LstmEstimator"),
    "cnn": ("services.phase.learned_estimator", "CnnEstimator"),
    # The same networks over the thigh IMU alone (input set thigh_sagittal): for an exo
    # with one IMU per leg, and the live fallback when a shank IMU is lost.
    "lstm_thigh": ("services.phase.learned_estimator", "LstmThighEstimator"),
    "cnn_thigh": ("services.phase.learned_estimator", "CnnThighEstimator"),
}
# Estimators that load a trained network and accept ``model_path`` (None: committed weights).
LEARNED = ("lstm", "cnn", "lstm_thigh", "cnn_thigh")
# The committed bundle's name for a network over an input set (services/phase/weights/).
_BUNDLE_SUFFIX = {"thigh_shank_sagittal": "", "thigh_sagittal": "_thigh"}


def bundle_name(model: str, input_set: str) -> str:
    """``lstm`` / ``cnn`` over thigh + shank, ``lstm_thigh`` / ``cnn_thigh`` over the
    thigh alone; another input set has no committed name (``{model}_{input_set}``)."""
    return model + _BUNDLE_SUFFIX.get(input_set, f"_{input_set}")


def create_estimator(
    name: str,
    model_path: str | None = None,
    members: int | None = None,
    imu_rate_hz: float | None = None,
) -> LegPhaseEstimator:
    """A fresh estimator; ``model_path`` selects other weights for a learned one, and
    ``members`` runs only the first N networks of an ensemble bundle. ``imu_rate_hz`` is
    the rate of the samples it will take (None: the rate a learned model was trained
    from); the other estimators work from the samples' timestamps."""
    try:
        module_name, class_name = REGISTRY[name]
    except KeyError:
        raise ConfigError(f"unknown phase estimator {name!r}; known: {sorted(REGISTRY)}") from None
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"phase estimator {name!r} is not available: {exc}") from exc
    factory = getattr(module, class_name)
    if name in LEARNED:
        return factory(model_path, members, imu_rate_hz)
    if model_path is not None or members is not None:
        raise ConfigError(f"phase estimator {name!r} takes no model_path or members")
    return factory()


def source_of(segments: tuple[str, ...]) -> PhaseSource:
    """The source of an estimator that always reads the same sensors."""
    if "thigh" in segments and "shank" in segments:
        return PhaseSource.THIGH_SHANK
    if "thigh" in segments:
        return PhaseSource.THIGH
    return PhaseSource.SHANK if "shank" in segments else PhaseSource.UNKNOWN


def estimator_factory(
    name: str,
    model_path: str | None = None,
    members: int | None = None,
    imu_rate_hz: float | None = None,
) -> Callable[[], LegPhaseEstimator]:
    """Fresh estimators of one kind on demand; a learned one's bundle is read once (a
    restart mid-walk must not wait on the disk)."""
    first = create_estimator(name, model_path, members, imu_rate_hz)  # errors surface here
    bundle = getattr(first, "bundle", None)
    if bundle is None:
        return lambda: create_estimator(name, model_path, members, imu_rate_hz)
    from services.phase.learned_estimator import LearnedPhaseEstimator

    made = [first]

    def make() -> LegPhaseEstimator:
        return made.pop() if made else LearnedPhaseEstimator(bundle, imu_rate_hz=imu_rate_hz)

    return make


# The thigh-only network that stands in for each thigh + shank one when a shank is lost:
# the CNN for both, chosen on the validation splits (committed folds: r 0.969 both,
# RMSE 0.92 % against the LSTM's 0.96 %; synthetic-only: r 0.976 / 0.973, RMSE 0.90 /
# 1.03 %; docs/phase.md "Thigh-only networks").
AUTO_FALLBACK = {"lstm": "cnn_thigh", "cnn": "cnn_thigh"}


def fallback_name(phase: PhaseConfig) -> str | None:
    """The fallback estimator ``phase.fallback`` asks for, or None (``none``, or an
    estimator that does not need the shank)."""
    if phase.fallback == "none":
        return None
    if phase.fallback == "auto":
        return AUTO_FALLBACK.get(phase.estimator)
    return phase.fallback


def configured_estimator(phase: PhaseConfig, imu_rate_hz: float) -> LegPhaseEstimator:
    """The estimator the phase service runs for its config, fed at ``imu_rate_hz``: with a
    fallback (``phase.fallback``), the configured one guarded by a thigh-only one that
    takes over while the shank IMU is lost (services/phase/sensor_fallback.py)."""
    make_primary = estimator_factory(
        phase.estimator, phase.model_path, phase.model_members, imu_rate_hz
    )
    fallback = fallback_name(phase)
    if fallback is None:
        return make_primary()
    primary = make_primary()
    if set(primary.required_segments) != {"thigh", "shank"}:
        raise ConfigError(
            f"phase.fallback {fallback!r} stands in for a thigh + shank estimator; "
            f"{phase.estimator!r} uses {list(primary.required_segments)}: set phase.fallback: none"
        )
    from services.phase.sensor_fallback import FallbackParams, SensorFallbackEstimator
    from services.phase.sensor_watch import WatchParams

    made = [primary]
    params = FallbackParams(
        return_strides=phase.fallback_return_strides,
        watch=WatchParams(stuck_samples=phase.sensor_stuck_frames),
    )
    return SensorFallbackEstimator(
        lambda: made.pop() if made else make_primary(),
        estimator_factory(fallback, None, None, imu_rate_hz),
        params,
    )
