"""Named actuator profiles: the parameters of one physical actuator, shipped as data.

A profile describes the device, not a service: the emulator emulates it
(services/motor_emul), and the optimizer scales it across gap radii and gear ratios
(services/optimizer). It lives in the shared library so that every service reads the
same file without importing another service.

A profile file is JSON::

    {"name": "...", "description": "...",
     "parameters": {"gap_radius_m": 0.039, "gear_ratio": 9.0, "j_m": ..., ...},
     "firmware": {"current_loop_bandwidth_hz": 1000.0},          (optional)
     "controller": {"kp": 0.5, "ki": 200.0, "kd": 0.0},            (optional)
     "provenance": {...}}                                        (optional, free form)

``parameters`` holds every field of the emulator's ``ActuatorParams`` (SI units) at the
profile's own gap radius and gear ratio. ``controller`` holds the torque loop's PID
gains tuned for this actuator, which the torque service uses unless its config sets its
own: the device decides which gains are stable, and a profile without them would leave
a user with an oscillating loop. ``provenance`` says where the numbers came from: "as
printed" for ``table3``, or the targets file, the fitted parameters with their
sensitivities and the residuals for a profile ``exo emulator calibrate`` wrote.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from exolink.errors import ConfigError

PROFILE_DIR = Path(__file__).resolve().parent / "actuator_profiles"
DEFAULT_PROFILE = "zhang2023-measured"

# Every field of services.motor_emul.actuator.ActuatorParams, in its order.
PARAMETER_NAMES = (
    "gap_radius_m",
    "gear_ratio",
    "j_m",
    "b_m",
    "k_t",
    "k_b",
    "r_ohm",
    "l_h",
    "v_max",
    "i_max_a",
    "tau_m_nominal_nm",
    "tau_m_max_nm",
    "motor_mass_kg",
    "k_c",
    "b_c",
)
# Damping and stiffness may be zero; every other parameter is a positive magnitude.
MAY_BE_ZERO = frozenset({"b_m", "k_c", "b_c"})
FIRMWARE_NAMES = ("current_loop_bandwidth_hz",)
CONTROLLER_NAMES = ("kp", "ki", "kd")
# The gains tuned on table3 (docs/torque.md), for a profile without a controller section.
TABLE3_GAINS = {"kp": 0.5, "ki": 200.0, "kd": 0.0}


@dataclass(frozen=True)
class ActuatorProfile:
    name: str
    description: str
    parameters: dict[str, float]
    firmware: dict[str, float] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    source: str = ""  # the file it was read from
    controller: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = f"actuator profile {self.name!r}" + (f" ({self.source})" if self.source else "")
        check_parameters(self.parameters, where)
        unknown = sorted(set(self.firmware) - set(FIRMWARE_NAMES))
        if unknown:
            raise ConfigError(f"{where}: unknown firmware keys {unknown}; known {FIRMWARE_NAMES}")
        for key, value in self.firmware.items():
            if not (_is_number(value) and value > 0):
                raise ConfigError(f"{where}: firmware {key} must be a number > 0, got {value!r}")
        unknown = sorted(set(self.controller) - set(CONTROLLER_NAMES))
        if unknown:
            raise ConfigError(
                f"{where}: unknown controller keys {unknown}; known {CONTROLLER_NAMES}"
            )
        for key, value in self.controller.items():
            if not (_is_number(value) and value >= 0):
                raise ConfigError(f"{where}: controller {key} must be a number >= 0, got {value!r}")

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "name": self.name,
            "description": self.description,
            "parameters": dict(self.parameters),
        }
        if self.firmware:
            out["firmware"] = dict(self.firmware)
        if self.controller:
            out["controller"] = dict(self.controller)
        if self.provenance:
            out["provenance"] = self.provenance
        return out

    def write(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2, ensure_ascii=False) + "\n")

    def with_parameters(self, **changes: float) -> ActuatorProfile:
        return ActuatorProfile(
            self.name,
            self.description,
            {**self.parameters, **changes},
            dict(self.firmware),
            dict(self.provenance),
            self.source,
            dict(self.controller),
        )


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def check_parameters(parameters: dict[str, float], where: str) -> None:
    """Every ActuatorParams field present, nothing else, each a finite number of its sign."""
    unknown = sorted(set(parameters) - set(PARAMETER_NAMES))
    missing = [name for name in PARAMETER_NAMES if name not in parameters]
    if unknown or missing:
        raise ConfigError(f"{where}: unknown keys {unknown}, missing {missing}")
    for name in PARAMETER_NAMES:
        value = parameters[name]
        if not _is_number(value):
            raise ConfigError(f"{where}: parameter {name} must be a finite number, got {value!r}")
        if value < 0 or (value == 0 and name not in MAY_BE_ZERO):
            sign = ">= 0" if name in MAY_BE_ZERO else "> 0"
            raise ConfigError(f"{where}: parameter {name} must be {sign}, got {value}")


def read_parameter_file(path: str | Path) -> dict[str, float]:
    """A bare parameter file (``ActuatorParams.to_json``): every parameter, checked."""
    file = Path(path)
    try:
        raw = json.loads(file.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"cannot read actuator file {file}: {exc}") from exc
    if not isinstance(raw, dict):
        raise ConfigError(f"actuator file {file} must hold a JSON object")
    check_parameters(raw, f"actuator file {file}")
    return dict(raw)


def shipped_profiles() -> list[str]:
    """The names of the profiles that come with the stack."""
    return sorted(path.stem for path in PROFILE_DIR.glob("*.json") if ".targets" not in path.name)


def profile_from_dict(raw: object, source: str = "") -> ActuatorProfile:
    where = f"actuator profile {source}" if source else "actuator profile"
    if not isinstance(raw, dict):
        raise ConfigError(f"{where} must hold a JSON object")
    allowed = {"name", "description", "parameters", "firmware", "controller", "provenance"}
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown}; allowed {sorted(allowed)}")
    if not isinstance(raw.get("name"), str) or not raw["name"]:
        raise ConfigError(f"{where} needs a 'name'")
    if not isinstance(raw.get("parameters"), dict):
        raise ConfigError(f"{where} needs a 'parameters' object")
    firmware = raw.get("firmware", {})
    controller = raw.get("controller", {})
    provenance = raw.get("provenance", {})
    if not all(isinstance(part, dict) for part in (firmware, controller, provenance)):
        raise ConfigError(f"{where}: 'firmware', 'controller' and 'provenance' must be objects")
    return ActuatorProfile(
        name=raw["name"],
        description=str(raw.get("description", "")),
        parameters=dict(raw["parameters"]),
        firmware=dict(firmware),
        provenance=dict(provenance),
        source=source,
        controller=dict(controller),
    )


def load_profile(name_or_path: str | Path) -> ActuatorProfile:
    """A shipped profile by name (``table3``, ``zhang2023-measured``) or a profile file."""
    text = str(name_or_path)
    if text in shipped_profiles():
        path = PROFILE_DIR / f"{text}.json"
    elif text.endswith(".json") or "/" in text:
        path = Path(text)
    else:
        raise ConfigError(
            f"unknown actuator profile {text!r}: shipped profiles are "
            f"{', '.join(shipped_profiles())}, or give a profile file (.json)"
        )
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"cannot read actuator profile {path}: {exc}") from exc
    return profile_from_dict(raw, str(path))
