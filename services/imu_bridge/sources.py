"""IMU sources for the bridge: a protocol, a lazy registry, and the source layer's wrappers.

A source yields :class:`GaitSample` objects (five sensors in the frames of docs/frames.md,
plus ground truth when it knows any) one at a time; ``None`` ends the stream. The node only
paces, publishes and stops; which source runs is configuration (``imu_bridge.source``):

========== ==================================================== ===========================
name       class                                                 what it is
========== ==================================================== ===========================
synthetic  ``sources.SyntheticImuSource``                        the seeded gait model
csv        ``gaitsim.csv_replay.CsvReplaySource``                a recorded walk, replayed
live       ``live_driver.LiveImuSource``                         real IMUs via a driver
mcap       ``mcap_replay.McapReplaySource``                      an ``exo record`` MCAP
========== ==================================================== ===========================

As in python-can's interface table, entries are (module, class) names imported on first
use, so one source's dependencies never slow down or break another; an import failure
becomes a :class:`ConfigError` saying the source is not available. Packages can add
sources through the ``exo.imu_sources`` entry-point group (value ``module:Class``).
Every class provides ``from_config(config, scenario) -> ImuSource``.

Scenario sensor faults (``imu_fault`` events) are applied here, in the source layer, by
wrapping whichever source runs in a :class:`FaultInjectingSource`.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Protocol, runtime_checkable

from exolink.config import ExoConfig
from exolink.errors import ConfigError
from exolink.scenario import Scenario
from gaitsim.sensor_faults import SensorFaultInjector, faults_from_scenario
from gaitsim.synthetic_source import (
    GaitParams,
    GaitSample,
    SyntheticGaitSource,
    resolve_seed,
    scenario_gait,
)

ENTRY_POINT_GROUP = "exo.imu_sources"

SOURCES: dict[str, tuple[str, str]] = {
    "synthetic": ("services.imu_bridge.sources", "SyntheticImuSource"),
    "csv": ("gaitsim.csv_replay", "CsvReplaySource"),
    "live": ("services.imu_bridge.live_driver", "LiveImuSource"),
    "mcap": ("services.imu_bridge.mcap_replay", "McapReplaySource"),
}


@runtime_checkable
class ImuSource(Protocol):
    """What the bridge node needs from a source.

    - ``rate_hz``: nominal sample rate; sample k is due ``k / rate_hz`` after the start.
    - ``self_paced``: True when ``step()`` blocks on real hardware, so the node must not
      pace it again.
    - ``step()``: the next sample, with non-decreasing ``t_s`` (strictly increasing for
      the built-in sources), or None at the end of the stream.
    - ``close()``: release what the source holds (a serial port, a file); the node calls
      it once, however the stream ended. Sources that hold nothing do nothing.
    """

    rate_hz: float
    self_paced: bool

    def step(self) -> GaitSample | None: ...

    def close(self) -> None: ...


class ImuSourceFactory(Protocol):
    @classmethod
    def from_config(cls, config: ExoConfig, scenario: Scenario | None) -> ImuSource: ...


def available_sources() -> list[str]:
    names = set(SOURCES)
    names.update(ep.name for ep in entry_points(group=ENTRY_POINT_GROUP))
    return sorted(names)


def source_class(name: str) -> type[ImuSourceFactory]:
    """The class registered as ``name``, imported now; ConfigError if unknown or broken."""
    if name in SOURCES:
        module_name, class_name = SOURCES[name]
    else:
        matches = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == name]
        if not matches:
            raise ConfigError(f"unknown IMU source {name!r}; known: {available_sources()}")
        module_name, _, class_name = matches[0].value.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"IMU source {name!r} is not available: {exc}") from exc
    try:
        return getattr(module, class_name)
    except AttributeError as exc:
        raise ConfigError(
            f"IMU source {name!r} is not available: {module_name} has no {class_name}"
        ) from exc


def open_source(config: ExoConfig, scenario: Scenario | None = None) -> ImuSource:
    """Build the configured source, with the scenario's sensor faults applied."""
    name = config.imu_bridge.source
    source = source_class(name).from_config(config, scenario)
    missing = [what for what in ("step", "close") if not callable(getattr(source, what, None))] + [
        what for what in ("rate_hz", "self_paced") if not hasattr(source, what)
    ]
    if missing:
        raise ConfigError(
            f"IMU source {name!r} ({type(source).__name__}) lacks {', '.join(missing)} "
            "of the ImuSource protocol (services/imu_bridge/sources.py)"
        )
    faults = faults_from_scenario(scenario)
    if faults:
        injector = SensorFaultInjector(faults, source.rate_hz, resolve_seed(config, scenario))
        source = FaultInjectingSource(source, injector)
    return source


class SyntheticImuSource:
    """The seeded synthetic gait model as an ImuSource (it never ends by itself)."""

    self_paced = False

    def __init__(self, inner: SyntheticGaitSource) -> None:
        self.inner = inner
        self.rate_hz = inner.rate_hz

    @classmethod
    def from_config(cls, config: ExoConfig, scenario: Scenario | None) -> SyntheticImuSource:
        bridge = config.imu_bridge
        if scenario is not None:
            params, timeline = scenario_gait(scenario)
        else:
            params = GaitParams(
                speed_mps=bridge.speed_mps, height_m=bridge.height_m, mass_kg=bridge.mass_kg
            )
            timeline = []
        seed = resolve_seed(config, scenario)
        return cls(
            SyntheticGaitSource(params, rate_hz=bridge.rate_hz, seed=seed, timeline=timeline)
        )

    def step(self) -> GaitSample:
        return self.inner.step()

    def step_block(self, n: int) -> list[GaitSample]:
        """The next n samples at once (offline users: the lock-step simulator)."""
        return self.inner.step_block(n)

    def close(self) -> None:
        """A model holds nothing to release."""


class FaultInjectingSource:
    """Any source, with a :class:`SensorFaultInjector` applied to every sample."""

    def __init__(self, inner: ImuSource, injector: SensorFaultInjector) -> None:
        self.inner = inner
        self.injector = injector
        self.rate_hz = inner.rate_hz
        self.self_paced = inner.self_paced

    def step(self) -> GaitSample | None:
        sample = self.inner.step()
        return None if sample is None else self.injector.apply(sample)

    def close(self) -> None:
        self.inner.close()
