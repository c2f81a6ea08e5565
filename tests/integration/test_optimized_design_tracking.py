"""The motor emulator running an optimised actuator: `exo optimize --emit-actuator` → the
lock-step chain (gait source, phase, torque controller, MIT codec, emulator) on walk-1.0.

Why 80 kg and not a child's mass: Table 3's rotor damping b_m = 0.01 N·m·s/rad does not
scale with the motor, so the reflected damping n²·b_m of the light, high-ratio optima
(1.85 N·m·s/rad at 30 kg against 0.81 for the paper's 9:1 actuator) drags the output as
it follows the knee at up to ~7 rad/s, and the torque loop cannot track 7.5 N·m of
assistance through it (docs/optimizer.md, "Running the emulator on a design"). The second
test pins that explanation down.
"""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path

import pytest
from rich.console import Console

from exolink.config import load_config
from exolink.firmware_variants import ranges_for_firmware
from offline.lockstep import simulate
from services.motor_emul.actuator import ActuatorParams
from services.motor_emul.core import MotorEmulatorCore
from services.optimizer.cli import optimize_command
from services.optimizer.solver import optimize_mass

DURATION_S = 6.0


def _emit(mass: str, path: Path) -> ActuatorParams:
    quiet = Console(file=io.StringIO(), width=160)
    assert optimize_command(mass, None, None, path, console=quiet) == 0
    return ActuatorParams.from_json(path)


def _track(actuator_file: Path) -> float:
    # The estimator of docs/optimizer.md's table: its phase errors roughen the reference,
    # which the damping-limited designs then fail to follow (the LSTM halves the 30 kg
    # design's error, 27 % → 13 %, and the gap to b_m / 4 stays).
    config = load_config(
        overrides=[f"motor_emul.actuator_file={actuator_file}", "phase.estimator=oscillator"]
    )
    return simulate(config, "walk-1.0", duration_s=DURATION_S).tracking_error_pct()


def test_emulator_tracks_assistance_on_an_optimised_design(tmp_path):
    path = tmp_path / "actuator_80kg.json"
    params = _emit("80", path)
    design = optimize_mass(80.0)
    table3 = ActuatorParams.from_table3()
    # The emulator really runs the emitted design, not Table 3 at 0.039 m / 9:1.
    assert params.gap_radius_m == pytest.approx(design.gap_radius_m)
    assert params.gear_ratio == pytest.approx(design.gear_ratio)
    assert abs(params.gap_radius_m - table3.gap_radius_m) > 5e-3
    assert abs(params.gear_ratio - table3.gear_ratio) > 2.0
    assert params.r_ohm != pytest.approx(table3.r_ohm)
    config = load_config(overrides=[f"motor_emul.actuator_file={path}"])
    core = MotorEmulatorCore.from_config(
        config.motor_emul, ranges_for_firmware(config.can.firmware)
    )
    assert {motor.params for motor in core.motors.values()} == {params}
    # It can deliver the 7.5 N·m peak assistance with room for the loop to correct.
    assert params.torque_limit_nm > 2 * config.torque.peak_assist_nm
    error = _track(path)
    assert error < 15.0, f"tracking error {error:.1f} % of peak on the 80 kg design"


def test_light_designs_are_limited_by_the_reflected_rotor_damping(tmp_path):
    path = tmp_path / "actuator_30kg.json"
    params = _emit("30", path)
    assert params.torque_limit_nm > 7.5  # enough peak torque: that is not the limit
    poor = _track(path)
    low_drag = tmp_path / "actuator_30kg_low_bm.json"
    low_drag.write_text(
        json.dumps(dataclasses.asdict(dataclasses.replace(params, b_m=params.b_m / 4)))
    )
    good = _track(low_drag)
    assert poor > 15.0 and good < 10.0, (poor, good)
