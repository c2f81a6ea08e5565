"""Fit an actuator profile to measured bench figures (`exo emulator calibrate`).

A targets file names a base profile, the parameters to fit and the figures measured on
the real actuator. Each figure is computed the way it was measured, on the emulator's
own characterisation runs (offline/motor_emul/characterise.py), and the free parameters
are fitted by ``scipy.optimize.least_squares`` on the relative residuals, in log space
(every free parameter is a positive magnitude).

Targets (any subset; each at most once):

* ``bandwidth_hz`` at ``amplitude_nm``: −3 dB of τ_a/t_ff, a t_ff chirp through the
  firmware's current loop with the output locked (the actuator in torque mode, no torque
  feedback; it is a property of the actuator, not of a controller).
* ``backdrive_rms_nm`` at ``speed_mps``: RMS τ_a of the unpowered actuator (winding open)
  over 10 strides of the synthetic gait's right knee.
* ``rise_time_s`` at ``amplitude_nm``: 10–90 % rise of τ_a after a t_ff step, output locked.
* ``stall_current_a`` at ``voltage_v``: the locked-rotor current of a voltage step, V/R.
* ``free_speed_rad_s`` at ``voltage_v``: the unloaded output speed, Eq. 7 at s = 0,
  V·k_t/(n(R·b_m + k_b·k_t)) (the emulator's DC speed agrees to 0.01 %, docs/can.md).

A fit refuses, with the reason, targets that leave more parameters free than figures
fix, and targets no parameter set within the bounds reaches.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from scipy.optimize import least_squares

from exolink.actuator_profile import ActuatorProfile, load_profile
from exolink.errors import ConfigError
from offline.motor_emul.characterise import (
    backdrive_rms,
    torque_chirp_bandwidth,
    torque_step_rise_time,
)
from services.motor_emul.actuator import ActuatorParams
from services.motor_emul.firmware import FirmwareConfig

TargetKind = Literal[
    "bandwidth_hz", "backdrive_rms_nm", "rise_time_s", "stall_current_a", "free_speed_rad_s"
]
# What each target is sensitive to, so that a fit whose free parameters cannot move a
# target is refused before it runs.
MOVED_BY: dict[str, frozenset[str]] = {
    "bandwidth_hz": frozenset(
        {"b_m", "k_c", "b_c", "j_m", "k_t", "k_b", "r_ohm", "l_h", "current_loop_bandwidth_hz"}
    ),
    "backdrive_rms_nm": frozenset({"b_m", "k_c", "b_c", "j_m"}),
    "rise_time_s": frozenset(
        {"b_m", "k_c", "b_c", "j_m", "k_t", "k_b", "r_ohm", "l_h", "current_loop_bandwidth_hz"}
    ),
    "stall_current_a": frozenset({"r_ohm"}),
    "free_speed_rad_s": frozenset({"b_m", "k_t", "k_b", "r_ohm"}),
}
FITTABLE = frozenset().union(*MOVED_BY.values())
FIRMWARE_PARAMETERS = frozenset({"current_loop_bandwidth_hz"})
# A free parameter whose base value is 0 (b_c) starts its search here.
ZERO_START = {"b_m": 1e-4, "k_c": 10.0, "b_c": 0.01}
BOUND_FACTOR = 1e3  # each parameter is searched within base / 1000 .. base × 1000


class Target(BaseModel):
    model_config = ConfigDict(extra="forbid")

    kind: TargetKind
    value: float = Field(gt=0)
    amplitude_nm: float | None = Field(default=None, gt=0)
    speed_mps: float | None = Field(default=None, gt=0)
    voltage_v: float | None = Field(default=None, gt=0)
    source: str = ""

    @model_validator(mode="after")
    def _conditions(self) -> Target:
        needs = {
            "bandwidth_hz": "amplitude_nm",
            "rise_time_s": "amplitude_nm",
            "backdrive_rms_nm": "speed_mps",
            "stall_current_a": "voltage_v",
            "free_speed_rad_s": "voltage_v",
        }[self.kind]
        given = {
            name
            for name in ("amplitude_nm", "speed_mps", "voltage_v")
            if getattr(self, name) is not None
        }
        if given != {needs}:
            raise ValueError(
                f"a {self.kind} target takes {needs} (and only it), got {sorted(given)}"
            )
        return self

    @property
    def label(self) -> str:
        units = {"amplitude_nm": "N·m", "speed_mps": "m/s", "voltage_v": "V"}
        for name, unit in units.items():
            value = getattr(self, name)
            if value is not None:
                return f"{self.kind} at {value:g} {unit}"
        return self.kind


class Targets(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1)
    description: str = ""
    base_profile: str = "table3"
    free: list[str] = Field(min_length=1)
    targets: list[Target] = Field(min_length=1)
    # Largest relative residual a reached target may keep.
    tolerance: float = Field(default=0.01, gt=0, lt=0.5)
    # The torque loop's gains tuned for the device (kp, ki, kd), copied into the profile;
    # without them the torque service uses table3's, which may not suit the fitted plant.
    controller: dict[str, float] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _consistent(self) -> Targets:
        unknown = sorted(set(self.free) - FITTABLE)
        if unknown:
            raise ValueError(f"cannot fit {unknown}; fittable parameters: {sorted(FITTABLE)}")
        if len(set(self.free)) != len(self.free):
            raise ValueError(f"free parameters {self.free} name one twice")
        kinds = [t.kind for t in self.targets]
        if len(set(kinds)) != len(kinds):
            raise ValueError(f"targets {kinds} name a figure twice")
        if len(self.free) > len(self.targets):
            raise ValueError(
                f"{len(self.targets)} target(s) cannot fix {len(self.free)} free parameters "
                f"{self.free}: free at most as many parameters as there are targets"
            )
        for target in self.targets:
            if not MOVED_BY[target.kind] & set(self.free):
                raise ValueError(
                    f"no free parameter moves {target.kind}; it depends on "
                    f"{sorted(MOVED_BY[target.kind])}"
                )
        return self


def load_targets(path: str | Path) -> Targets:
    file = Path(path)
    try:
        raw = json.loads(file.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"cannot read targets file {file}: {exc}") from exc
    try:
        return Targets.model_validate(raw)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'file'}: {e['msg']}" for e in exc.errors()
        )
        raise ConfigError(f"targets file {file}: {problems}") from None


# ----------------------------------------------------------------------------- figures


def _firmware(values: dict[str, float]) -> FirmwareConfig:
    return FirmwareConfig(current_loop_bandwidth_hz=values["current_loop_bandwidth_hz"])


def emulator_figure(target: Target, params: ActuatorParams, firmware: FirmwareConfig) -> float:
    """The target's figure for this actuator, measured as the bench measured it."""
    if target.kind == "bandwidth_hz":
        # Wide enough that a candidate far above the target still shows its −3 dB point.
        f1 = max(120.0, 4.0 * target.value)
        try:
            result = torque_chirp_bandwidth(
                params,
                amplitude_nm=target.amplitude_nm,  # type: ignore[arg-type]
                f1_hz=f1,
                command_rate_hz=max(4000.0, 16.0 * f1),
                firmware_config=firmware,
            )
        except ConfigError:
            return f1 / 1.5  # no −3 dB point inside the chirp: at least this
        return result.bandwidth_hz
    if target.kind == "backdrive_rms_nm":
        return backdrive_rms(params, speed_mps=target.speed_mps).rms_nm  # type: ignore[arg-type]
    if target.kind == "rise_time_s":
        return torque_step_rise_time(
            params,
            amplitude_nm=target.amplitude_nm,  # type: ignore[arg-type]
            firmware_config=firmware,
        )
    if target.kind == "stall_current_a":
        return target.voltage_v / params.r_ohm  # type: ignore[operator]
    # free_speed_rad_s
    p = params
    return target.voltage_v * p.k_t / (p.gear_ratio * (p.r_ohm * p.b_m + p.k_b * p.k_t))  # type: ignore[operator]


# ----------------------------------------------------------------------------- the fit


@dataclass(frozen=True)
class FittedParameter:
    name: str
    base: float
    value: float
    at_bound: bool
    # ∂ ln(figure) / ∂ ln(parameter) at the fit, per target label.
    sensitivity: dict[str, float]


@dataclass(frozen=True)
class TargetResidual:
    label: str
    target: float
    base: float  # the base profile's figure
    fitted: float

    @property
    def relative(self) -> float:
        return (self.fitted - self.target) / self.target


@dataclass(frozen=True)
class Calibration:
    targets: Targets
    profile: ActuatorProfile
    parameters: list[FittedParameter]
    residuals: list[TargetResidual]
    evaluations: int


class UnreachableTargets(ConfigError):
    """No parameter set within the bounds reaches the targets."""


Progress = Callable[[int, dict[str, float], list[float]], None]


def calibrate(
    targets: Targets,
    *,
    targets_file: str = "",
    out_file: str = "",
    progress: Progress | None = None,
) -> Calibration:
    """Fit ``targets.free`` of the base profile to the targets; see the module docstring."""
    base = load_profile(targets.base_profile)
    base_values = {
        **base.parameters,
        "current_loop_bandwidth_hz": base.firmware.get("current_loop_bandwidth_hz", 1000.0),
    }
    start = {
        name: base_values[name] if base_values[name] > 0 else ZERO_START[name]
        for name in targets.free
    }
    x0 = np.log([start[name] for name in targets.free])
    lower = x0 - math.log(BOUND_FACTOR)
    upper = x0 + math.log(BOUND_FACTOR)
    evaluations = 0

    def figures(values: dict[str, float]) -> list[float]:
        params = ActuatorParams(**{k: v for k, v in values.items() if k not in FIRMWARE_PARAMETERS})
        return [emulator_figure(t, params, _firmware(values)) for t in targets.targets]

    def values_at(x: np.ndarray) -> dict[str, float]:
        return {**base_values, **dict(zip(targets.free, np.exp(x).tolist(), strict=True))}

    def residuals(x: np.ndarray) -> np.ndarray:
        nonlocal evaluations
        values = values_at(x)
        figs = figures(values)
        evaluations += 1
        if progress is not None:
            progress(evaluations, {n: values[n] for n in targets.free}, figs)
        return np.array(
            [(f - t.value) / t.value for f, t in zip(figs, targets.targets, strict=True)]
        )

    solution = least_squares(
        residuals,
        x0,
        bounds=(lower, upper),
        x_scale=1.0,
        diff_step=1e-3,
        xtol=1e-6,
        ftol=1e-8,
        gtol=1e-10,
        max_nfev=60 * len(targets.free),
    )
    fitted_values = values_at(solution.x)
    fitted_figures = figures(fitted_values)
    base_figures = figures(base_values)
    labels = [t.label for t in targets.targets]
    residual_rows = [
        TargetResidual(label, t.value, b, f)
        for label, t, b, f in zip(
            labels, targets.targets, base_figures, fitted_figures, strict=True
        )
    ]
    # ∂ln y/∂ln p = (∂r/∂x)·(target/y): the solver's Jacobian is of relative residuals.
    jac = np.asarray(solution.jac)
    scale = np.array([t.value / f for t, f in zip(targets.targets, fitted_figures, strict=True)])
    sensitivity = jac * scale[:, None]
    rows = [
        FittedParameter(
            name,
            base_values[name],
            fitted_values[name],
            # Within 5 % of a bound: the solver stops short of it by its own tolerance.
            bool(min(solution.x[j] - lower[j], upper[j] - solution.x[j]) < 0.05),
            {label: float(sensitivity[i, j]) for i, label in enumerate(labels)},
        )
        for j, name in enumerate(targets.free)
    ]
    missed = [r for r in residual_rows if abs(r.relative) > targets.tolerance]
    if missed:
        raise UnreachableTargets(
            "no parameter set reaches the targets with "
            + ", ".join(f"{p.name} free{' (at its bound)' if p.at_bound else ''}" for p in rows)
            + ": "
            + "; ".join(
                f"{r.label} {r.target:g} wanted, {r.fitted:.4g} is the closest "
                f"({100 * r.relative:+.1f} %)"
                for r in missed
            )
            + ". Best parameters: "
            + ", ".join(f"{p.name} = {p.value:.4g}" for p in rows)
            + ". Free another parameter, or check the figures."
        )
    profile = ActuatorProfile(
        name=targets.name,
        description=targets.description,
        parameters={k: fitted_values[k] for k in base.parameters},
        firmware={"current_loop_bandwidth_hz": fitted_values["current_loop_bandwidth_hz"]},
        controller=dict(targets.controller),
        provenance=_provenance(
            targets,
            f"{targets_file or '<targets>'} --out {out_file or '<profile>'}",
            rows,
            residual_rows,
            evaluations,
        ),
    )
    return Calibration(targets, profile, rows, residual_rows, evaluations)


def _provenance(
    targets: Targets,
    arguments: str,
    rows: list[FittedParameter],
    residual_rows: list[TargetResidual],
    evaluations: int,
) -> dict[str, Any]:
    return {
        "kind": "fitted",
        "command": f"exo emulator calibrate --targets {arguments}",
        "base_profile": targets.base_profile,
        "targets": [t.model_dump(exclude_none=True) for t in targets.targets],
        "fitted": {
            p.name: {
                "base": p.base,
                "value": _round(p.value),
                "at_bound": p.at_bound,
                "sensitivity": {k: _round(v) for k, v in p.sensitivity.items()},
            }
            for p in rows
        },
        "residuals": {
            r.label: {
                "target": r.target,
                "base_profile": _round(r.base),
                "fitted": _round(r.fitted),
                "relative": _round(r.relative),
            }
            for r in residual_rows
        },
        "evaluations": evaluations,
    }


def _round(value: float) -> float:
    return float(f"{value:.6g}")
