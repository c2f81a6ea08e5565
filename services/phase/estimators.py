"""Estimator registry: name → lazily imported factory.

Every estimator folds in IMU samples of one leg and returns a :class:`PhaseOutput`.
A name whose module fails to import (e.g. torch missing) raises a clear
:class:`ConfigError` instead of a bare ImportError deep inside a node.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from typing import Protocol

from exolink.config import PhaseConfig
from exolink.errors import ConfigError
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
}
# Estimators that load a trained network and accept ``model_path`` (None: committed weights).
LEARNED = ("lstm", "cnn")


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


def configured_estimator(phase: PhaseConfig, imu_rate_hz: float) -> LegPhaseEstimator:
    """The estimator the phase service runs for its config, fed at ``imu_rate_hz``."""
    return create_estimator(phase.estimator, phase.model_path, phase.model_members, imu_rate_hz)
