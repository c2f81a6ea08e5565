"""Scenarios: a declarative timeline of gait changes and injected events.

A scenario is a small YAML file::

    name: abrupt-stop
    description: Walk at 1.0 m/s, stop abruptly for 2 s, walk again.
    duration_s: 20
    seed: 0
    gait: {speed_mps: 1.0}
    events:
      - {t: 8.0, action: stop, duration_s: 2.0}
      - {t: 12.0, action: speed, value: 1.5}
      - {t: 14.0, action: kill, service: phase}
      - {t: 15.0, action: pause, service: recorder, duration_s: 5.0}
      - {t: 16.0, action: imu_fault, side: right, segment: thigh, fault: dropout,
         duration_s: 0.5}

Gait actions (``speed``, ``stop``) are executed by imu_bridge's gait source on the
simulation clock, and so are sensor faults (``imu_fault``: dropout, stuck, spike or nan on
one sensor for ``duration_s``; gaitsim/sensor_faults.py); ``can_fault`` (an
emulated-driver fault: ``fault`` one of exolink.config.CAN_FAULT_KINDS, ``value``,
``duration_s``, optional ``side``) is executed by motor_emul on the same simulation clock,
mapped from its own clock through the knee playback offset; ``kill`` (SIGKILL) and
``pause`` (SIGSTOP for ``duration_s``, then SIGCONT: a frozen process, such as a
stopped observer) are executed by the launcher on the wall clock from the moment the
IMU stream starts. Built-in
scenarios live in ``deploy/scenarios``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from exolink.config import CAN_FAULT_KINDS, check_can_fault
from exolink.errors import ConfigError

BUILTIN_DIR = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"

GAIT_ACTIONS = ("speed", "stop")
SENSOR_ACTIONS = ("imu_fault",)
# Emulated-driver faults, executed by motor_emul on the simulation clock (docs/can.md).
CAN_ACTIONS = ("can_fault",)
IMU_FAULTS = ("dropout", "stuck", "spike", "nan")
LAUNCHER_ACTIONS = ("kill", "pause")
# The sensors a fault can hit: (side, segment) as in docs/frames.md.
IMU_SENSORS = (
    ("left", "thigh"),
    ("left", "shank"),
    ("right", "thigh"),
    ("right", "shank"),
    ("center", "pelvis"),
)


class GaitSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")
    speed_mps: float = Field(default=1.0, ge=0.0, le=2.5)
    height_m: float = Field(default=1.55, gt=0.5, lt=2.5)
    mass_kg: float = Field(default=45.0, gt=5, lt=200)
    pattern: Literal["normal", "crouch"] = "normal"


class ScenarioEvent(BaseModel):
    model_config = ConfigDict(extra="forbid")
    t: float = Field(ge=0.0)
    action: Literal["speed", "stop", "kill", "pause", "imu_fault", "can_fault"]
    value: float | None = None
    duration_s: float | None = Field(default=None, gt=0)
    service: str | None = None
    side: Literal["left", "right", "center"] | None = None
    segment: Literal["thigh", "shank", "pelvis"] | None = None
    # imu_fault: dropout/stuck/spike/nan; can_fault: a kind of exolink.config.CAN_FAULT_KINDS.
    fault: (
        Literal[
            "dropout",
            "stuck",
            "spike",
            "nan",
            "drop",
            "delay",
            "silence",
            "encoder_stuck",
            "current_bias",
            "over_temperature",
        ]
        | None
    ) = None

    @model_validator(mode="after")
    def _fields_for_action(self) -> ScenarioEvent:
        if self.action == "speed" and (self.value is None or not 0.0 <= self.value <= 2.5):
            raise ValueError("a speed event needs value in [0, 2.5] m/s")
        if self.action == "stop" and self.duration_s is None:
            raise ValueError("a stop event needs duration_s")
        if self.action == "kill" and not self.service:
            raise ValueError("a kill event needs service")
        if self.action == "pause" and (not self.service or self.duration_s is None):
            raise ValueError("a pause event needs service and duration_s")
        if self.action == "can_fault":
            if self.fault not in CAN_FAULT_KINDS:
                raise ValueError(f"a can_fault event needs fault among {CAN_FAULT_KINDS}")
            if self.side == "center" or self.segment is not None:
                raise ValueError("a can_fault event takes side left/right (or none: all motors)")
            check_can_fault(self.fault, self.value, self.duration_s)
            return self
        if self.action == "imu_fault":
            if self.fault not in IMU_FAULTS or self.duration_s is None:
                raise ValueError("an imu_fault event needs fault and duration_s")
            if (self.side, self.segment) not in IMU_SENSORS:
                raise ValueError(f"an imu_fault event needs side/segment among {IMU_SENSORS}")
        elif self.side is not None or self.segment is not None or self.fault is not None:
            raise ValueError("side, segment and fault belong to imu_fault/can_fault events only")
        return self


class Scenario(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    description: str
    duration_s: float = Field(default=20.0, gt=0)
    seed: int = 0
    gait: GaitSettings = Field(default_factory=GaitSettings)
    events: list[ScenarioEvent] = Field(default_factory=list)

    def gait_events(self) -> list[ScenarioEvent]:
        return sorted((e for e in self.events if e.action in GAIT_ACTIONS), key=lambda e: e.t)

    def sensor_fault_events(self) -> list[ScenarioEvent]:
        return sorted((e for e in self.events if e.action in SENSOR_ACTIONS), key=lambda e: e.t)

    def can_fault_events(self) -> list[ScenarioEvent]:
        return sorted((e for e in self.events if e.action in CAN_ACTIONS), key=lambda e: e.t)

    def launcher_events(self) -> list[ScenarioEvent]:
        return sorted((e for e in self.events if e.action in LAUNCHER_ACTIONS), key=lambda e: e.t)

    def stop_intervals(self) -> list[tuple[float, float]]:
        """Commanded stops as (start, end) in scenario time; the true intervals come from truth."""
        return [(e.t, e.t + (e.duration_s or 0.0)) for e in self.events if e.action == "stop"]


def list_builtin() -> list[Scenario]:
    return [load_scenario(path) for path in sorted(BUILTIN_DIR.glob("*.yaml"))]


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name, or a scenario file by path."""
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml") or not path.exists():
        # Names like "walk-1.0" have a dot but are built-in names, not paths.
        path = BUILTIN_DIR / f"{name_or_path}.yaml"
        if not path.exists():
            known = ", ".join(p.stem for p in sorted(BUILTIN_DIR.glob("*.yaml")))
            raise ConfigError(f"unknown scenario {name_or_path!r}; built-in ones are: {known}")
    try:
        tree = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read scenario {path}: {exc}") from exc
    try:
        return Scenario.model_validate(tree)
    except ValidationError as exc:
        raise ConfigError(f"invalid scenario {path}: {exc}") from exc
