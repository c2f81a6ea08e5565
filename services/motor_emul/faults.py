"""Fault injection for the motor emulator: a pure schedule of bus and driver faults.

Each fault is active on ``[start_s, start_s + duration_s)`` of the emulator clock (seconds
since the core's ``t0_s``; ``duration_s = None`` lasts for the rest of the run). The
injector only answers questions — "is this frame lost?", "how late is this reply?", "what
does this motor's hardware suffer now?" — and the core turns the answers into what the
real driver would put on the bus (docs/can.md, "Fault injection"):

* ``drop`` (value = probability): a frame addressed to the driver is lost on the bus; the
  driver never sees it, so it neither acts on it nor replies. Seeded, so runs repeat.
* ``delay`` (value = ms): the driver's reply and the sensor frame leave that much later.
* ``silence``: bus-off; the driver neither receives nor transmits (its watchdog then zeroes
  the current after ``watchdog_s``, as the real one would).
* ``encoder_stuck``: the encoder reading freezes; the firmware reports ENCODER after the
  detection delay and latches it (gate off) until cleared, as for any driver fault.
* ``current_bias`` (value = A): the current sensor reads I + bias; the current loop then
  regulates the wrong current and the reply's torque (k_t·n·measured I) disagrees with
  the torque sensor.
* ``over_temperature`` (value = heating ramp °C/s, default 20): the winding heats that much
  faster than its I²R; the firmware's own threshold then sets OVER_TEMPERATURE.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterable
from dataclasses import dataclass

from exolink.config import CAN_FAULT_KINDS, CanFaultConfig, check_can_fault
from exolink.errors import ConfigError
from exolink.scenario import Scenario, ScenarioEvent

DEFAULT_HEATING_C_PER_S = 20.0
MOTOR_KINDS = ("encoder_stuck", "current_bias", "over_temperature")
BUS_KINDS = ("drop", "delay", "silence")


@dataclass(frozen=True, slots=True)
class CanFault:
    kind: str
    start_s: float
    duration_s: float | None = None
    value: float | None = None
    side: str | None = None  # None: every motor

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start_s) and self.start_s >= 0):
            raise ConfigError(f"CAN fault start_s must be finite and >= 0, got {self.start_s}")
        if self.side not in (None, "left", "right"):
            raise ConfigError(f"CAN fault side must be left, right or None, got {self.side!r}")
        try:
            check_can_fault(self.kind, self.value, self.duration_s)
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc

    @classmethod
    def from_config(cls, fault: CanFaultConfig) -> CanFault:
        return cls(fault.kind, fault.start_s, fault.duration_s, fault.value, fault.side)

    @property
    def end_s(self) -> float:
        return math.inf if self.duration_s is None else self.start_s + self.duration_s

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s

    def applies_to(self, side: str | None) -> bool:
        return self.side is None or self.side == side


@dataclass(frozen=True, slots=True)
class MotorFaultState:
    """What one motor's hardware suffers at one instant."""

    encoder_frozen: bool = False
    encoder_error: bool = False  # detection delay elapsed: report ENCODER
    current_bias_a: float = 0.0
    heating_c_per_s: float = 0.0


class FaultInjector:
    """A schedule of :class:`CanFault`; pure apart from its seeded drop RNG."""

    def __init__(
        self, faults: Iterable[CanFault] = (), *, encoder_detect_s: float = 0.005, seed: int = 0
    ) -> None:
        if not (math.isfinite(encoder_detect_s) and encoder_detect_s >= 0):
            raise ConfigError(f"encoder_detect_s must be >= 0, got {encoder_detect_s}")
        self.encoder_detect_s = float(encoder_detect_s)
        self.faults: list[CanFault] = []
        self._rng = random.Random(seed)
        self.dropped = 0
        self.silenced = 0
        self.delayed = 0
        for fault in faults:
            self.add(fault)

    def add(self, fault: CanFault) -> None:
        if fault.kind not in CAN_FAULT_KINDS:
            raise ConfigError(f"unknown CAN fault kind {fault.kind!r}")
        self.faults.append(fault)

    def __bool__(self) -> bool:
        return bool(self.faults)

    def _active(self, t_s: float, kind: str, side: str | None) -> list[CanFault]:
        return [f for f in self.faults if f.kind == kind and f.active(t_s) and f.applies_to(side)]

    # ------------------------------------------------------------------ bus side

    def receives(self, t_s: float, side: str | None) -> bool:
        """Whether the driver of ``side`` sees a frame sent to it at ``t_s`` (counts losses)."""
        if self._active(t_s, "silence", side):
            self.silenced += 1
            return False
        for fault in self._active(t_s, "drop", side):
            if self._rng.random() < (fault.value or 0.0):
                self.dropped += 1
                return False
        return True

    def transmits(self, t_s: float, side: str | None) -> bool:
        """Whether the driver of ``side`` can put a frame on the bus at ``t_s`` (not bus-off)."""
        return not self._active(t_s, "silence", side)

    def reply_delay_s(self, t_s: float, side: str | None) -> float:
        delays = [f.value or 0.0 for f in self._active(t_s, "delay", side)]
        if not delays:
            return 0.0
        self.delayed += 1
        return max(delays) / 1e3

    # ------------------------------------------------------------------ hardware side

    def motor_state(self, t_s: float, side: str | None) -> MotorFaultState:
        stuck = self._active(t_s, "encoder_stuck", side)
        bias = sum(f.value or 0.0 for f in self._active(t_s, "current_bias", side))
        heating = sum(
            DEFAULT_HEATING_C_PER_S if f.value is None else f.value
            for f in self._active(t_s, "over_temperature", side)
        )
        return MotorFaultState(
            encoder_frozen=bool(stuck),
            encoder_error=any(t_s >= f.start_s + self.encoder_detect_s for f in stuck),
            current_bias_a=bias,
            heating_c_per_s=heating,
        )


class ScenarioFaultSchedule:
    """A scenario's ``can_fault`` events, released on the simulation clock.

    The node only knows its own clock; the knee playback maps it onto the simulation
    clock of the truth stream (``sim = now − offset − delay``: the instant whose knee the
    emulator is playing). An event at scenario time ``t`` is released once that mapped
    time reaches ``t`` and is back-dated to it, so a late check does not lengthen it.
    """

    def __init__(self, events: Iterable[ScenarioEvent]) -> None:
        self._pending: list[ScenarioEvent] = sorted(
            (e for e in events if e.action == "can_fault"), key=lambda e: e.t
        )

    @classmethod
    def from_scenario(cls, scenario: Scenario | None) -> ScenarioFaultSchedule:
        return cls(scenario.can_fault_events() if scenario is not None else ())

    @property
    def pending(self) -> int:
        return len(self._pending)

    def due(self, sim_now_s: float, emulator_now_s: float) -> list[CanFault]:
        """Faults whose scenario time has come, with start_s on the emulator clock."""
        released: list[CanFault] = []
        while self._pending and self._pending[0].t <= sim_now_s:
            event = self._pending.pop(0)
            late = sim_now_s - event.t
            released.append(
                CanFault(
                    kind=str(event.fault),
                    start_s=max(0.0, emulator_now_s - late),
                    duration_s=event.duration_s,
                    value=event.value,
                    side=event.side,
                )
            )
        return released
