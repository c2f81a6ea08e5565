"""Beyond the paper: how the optimum for one body mass moves when one modelling input does.

Each input is scaled by every factor in turn with the others at their settings; the
baseline row (factor 1) is the design the other rows are compared with.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

from services.optimizer.constraints import DesignSettings
from services.optimizer.solver import Design, optimize_mass

DEFAULT_FACTORS = (0.8, 1.2)


def _scale_stiffness(settings: DesignSettings, factor: float) -> DesignSettings:
    return replace(settings, k_c=settings.stiffness * factor)


def _scale_knee_amplitude(settings: DesignSettings, factor: float) -> DesignSettings:
    traj = settings.trajectory
    return replace(
        settings,
        trajectory=replace(traj, amplitudes_rad=tuple(a * factor for a in traj.amplitudes_rad)),
    )


def _scale_supply_voltage(settings: DesignSettings, factor: float) -> DesignSettings:
    return replace(settings, motor=replace(settings.motor, V_max=settings.motor.V_max * factor))


#: name → (label, unit, the value at the settings, how to scale it)
PARAMETERS: dict[
    str,
    tuple[
        str,
        str,
        Callable[[DesignSettings], float],
        Callable[[DesignSettings, float], DesignSettings],
    ],
] = {
    "k_c": ("wearable stiffness k_c", "N·m/rad", lambda s: s.stiffness, _scale_stiffness),
    "knee_amplitude": (
        "knee-trajectory amplitude",
        "rad RMS",
        lambda s: _rms_amplitude(s),
        _scale_knee_amplitude,
    ),
    "v_max": ("supply voltage V_max", "V", lambda s: s.motor.V_max, _scale_supply_voltage),
}


def _rms_amplitude(settings: DesignSettings) -> float:
    return float(sum(a * a for a in settings.trajectory.amplitudes_rad) / 2.0) ** 0.5


@dataclass(frozen=True)
class SensitivityRow:
    parameter: str  # a key of PARAMETERS, or "baseline"
    factor: float
    value: float  # the varied input's value in its unit
    design: Design
    mass_change: float  # relative to the baseline design's actuator mass


def sensitivity(
    body_mass_kg: float,
    settings: DesignSettings | None = None,
    factors: Sequence[float] = DEFAULT_FACTORS,
    parameters: Sequence[str] = tuple(PARAMETERS),
) -> list[SensitivityRow]:
    """The baseline design, then one row per (parameter, factor)."""
    settings = settings or DesignSettings()
    base = optimize_mass(body_mass_kg, settings)
    rows = [SensitivityRow("baseline", 1.0, float("nan"), base, 0.0)]
    for name in parameters:
        _, _, value_of, scale = PARAMETERS[name]
        for factor in factors:
            varied = scale(settings, float(factor))
            design = optimize_mass(body_mass_kg, varied)
            rows.append(
                SensitivityRow(
                    name,
                    float(factor),
                    value_of(varied),
                    design,
                    design.mass_kg / base.mass_kg - 1.0,
                )
            )
    return rows
