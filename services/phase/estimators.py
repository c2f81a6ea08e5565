"""Estimator registry: name → lazily imported factory.

Every estimator folds in IMU samples of one leg and returns a :class:`PhaseOutput`.
A name whose module fails to import (e.g. torch missing) raises a clear
:class:`ConfigError` instead of a bare ImportError deep inside a node.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from typing import Protocol

from exolink.errors import ConfigError
from services.phase.oscillator import PhaseOutput


class LegPhaseEstimator(Protocol):
    """Consumes one leg's IMU samples in time order."""

    required_segments: tuple[str, ...]

    def update(self, t_s: float, segment: str, gyro: Sequence[float],
               accel: Sequence[float]) -> PhaseOutput | None:
        """Fold in one sample; return an estimate when this sample completes one."""
        ...


REGISTRY: dict[str, tuple[str, str]] = {
    "oscillator": ("services.phase.oscillator_estimator", "OscillatorEstimator"),
}


def create_estimator(name: str) -> LegPhaseEstimator:
    try:
        module_name, class_name = REGISTRY[name]
    except KeyError:
        raise ConfigError(f"unknown phase estimator {name!r}; known: {sorted(REGISTRY)}") from None
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"phase estimator {name!r} is not available: {exc}") from exc
    factory = getattr(module, class_name)
    return factory()
