"""``exo emulator ...``: actuator profiles, their characterisation and their calibration.

Wired into the ``exo`` app by ``app.add_typer(emulator_app, name="emulator")``
(deploy/cli.py).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from exolink.actuator_profile import load_profile, shipped_profiles
from exolink.errors import ConfigError
from offline.motor_emul.calibrate import (
    Calibration,
    Target,
    UnreachableTargets,
    calibrate,
    emulator_figure,
    load_targets,
)
from services.motor_emul.actuator import ActuatorParams
from services.motor_emul.firmware import FirmwareConfig

emulator_app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    help="Actuator profiles: list, characterise, calibrate to bench measurements.",
)
console = Console()
err_console = Console(stderr=True)

# The paper's bench figures (§6.1), the characterisation table's rows (docs/can.md).
PAPER_FIGURES = (
    Target(kind="bandwidth_hz", value=40.2, amplitude_nm=16.0),
    Target(kind="backdrive_rms_nm", value=0.30, speed_mps=1.0),
)


def _fail(message: str) -> typer.Exit:
    err_console.print(f"[bold red]error:[/] {message}")
    return typer.Exit(2)


@emulator_app.command("profiles")
def profiles_command() -> None:
    """The shipped actuator profiles (set one with motor_emul.actuator_profile)."""
    table = Table("profile", "b_m", "k_c", "b_c", "J_m", "description")
    for name in shipped_profiles():
        profile = load_profile(name)
        p = profile.parameters
        table.add_row(
            name,
            f"{p['b_m']:.4g}",
            f"{p['k_c']:.4g}",
            f"{p['b_c']:.4g}",
            f"{p['j_m']:.4g}",
            profile.description,
        )
    console.print(table)


@emulator_app.command("characterise")
def characterise_command(
    profile: Annotated[
        list[str] | None,
        typer.Option(help="Profile name or file; repeatable. Default: every shipped profile."),
    ] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Also write the figures.")] = None,
) -> None:
    """The paper's bench figures on each profile's emulator, against the measured ones."""
    names = profile or shipped_profiles()
    rows: dict[str, dict[str, float]] = {}
    try:
        for name in names:
            loaded = load_profile(name)
            params = ActuatorParams.from_profile(loaded)
            firmware = FirmwareConfig(
                current_loop_bandwidth_hz=loaded.firmware.get("current_loop_bandwidth_hz", 1000.0)
            )
            rows[loaded.name] = {
                t.label: emulator_figure(t, params, firmware) for t in PAPER_FIGURES
            }
    except ConfigError as exc:
        raise _fail(str(exc)) from None
    table = Table("figure", *rows, "measured (paper)")
    for target in PAPER_FIGURES:
        table.add_row(
            target.label,
            *(f"{rows[name][target.label]:.3g}" for name in rows),
            f"{target.value:g}",
        )
    console.print(table)
    if json_out is not None:
        json_out.write_text(json.dumps(rows, indent=2) + "\n")


@emulator_app.command("calibrate")
def calibrate_command(
    targets: Annotated[Path, typer.Option(help="Targets file (JSON; docs/can.md, 'Profiles').")],
    out: Annotated[Path, typer.Option(help="Where to write the fitted profile (JSON).")],
) -> None:
    """Fit an actuator profile's free parameters to measured bench figures."""
    try:
        spec = load_targets(targets)
    except ConfigError as exc:
        raise _fail(str(exc)) from None
    console.print(
        f"fitting {', '.join(spec.free)} of [bold]{spec.base_profile}[/] to "
        + "; ".join(f"{t.label} = {t.value:g}" for t in spec.targets)
    )
    started = time.monotonic()

    def progress(count: int, values: dict[str, float], figures: list[float]) -> None:
        shown = ", ".join(f"{k} {v:.4g}" for k, v in values.items())
        got = ", ".join(f"{f:.4g}" for f in figures)
        console.print(f"  [dim]run {count:3d}  {shown}  →  {got}[/]")

    try:
        result = calibrate(spec, targets_file=str(targets), out_file=str(out), progress=progress)
    except UnreachableTargets as exc:
        raise _fail(str(exc)) from None
    except ConfigError as exc:
        raise _fail(str(exc)) from None
    _print_calibration(result, time.monotonic() - started)
    result.profile.write(out)
    console.print(f"profile {result.profile.name!r} written to {out}")


def _print_calibration(result: Calibration, elapsed_s: float) -> None:
    labels = [r.label for r in result.residuals]
    table = Table("parameter", "base", "fitted", *(f"∂ln y/∂ln p: {label}" for label in labels))
    for p in result.parameters:
        table.add_row(
            p.name,
            f"{p.base:.4g}",
            f"{p.value:.4g}" + (" (bound)" if p.at_bound else ""),
            *(f"{p.sensitivity[label]:+.3f}" for label in labels),
        )
    console.print(table)
    residuals = Table("target", "measured", "base profile", "fitted", "residual")
    for r in result.residuals:
        residuals.add_row(
            r.label,
            f"{r.target:g}",
            f"{r.base:.4g}",
            f"{r.fitted:.4g}",
            f"{100 * r.relative:+.2f} %",
        )
    console.print(residuals)
    console.print(f"{result.evaluations} characterisation runs in {elapsed_s:.0f} s")
