"""``exo optimize``: sweep body masses, print the designs, write JSON / figure / actuator file.

Exit codes: 0 every mass has a feasible design; 1 at least one mass is infeasible (the
outputs are still written and the table says which constraint failed); 2 bad input
(``--mass`` syntax or range, unwritable paths).
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from exolink.errors import ConfigError
from services.optimizer.constraints import (
    MAX_BODY_MASS_KG,
    MIN_BODY_MASS_KG,
    DesignSettings,
)
from services.optimizer.report import (
    actuator_file_dict,
    plot_results,
    results_to_dict,
    sensitivity_to_dict,
    write_json,
)
from services.optimizer.sensitivity import PARAMETERS, SensitivityRow, sensitivity
from services.optimizer.solver import Design, evaluate_grid, optimize_mass

_NUMBER = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
_SPEC = re.compile(rf"^\s*({_NUMBER})\s*(?::\s*({_NUMBER})\s*:\s*({_NUMBER})\s*)?$")
MAX_MASSES = 10_000
# Table-only labels for the active set, matching the column headers (JSON keeps the names).
_SHORT = {
    "torque": "τ_a",
    "speed": "ω",
    "bandwidth": "Ω_n",
    "backdrive": "τ_b",
    "gap_radius_min": "r_g min",
    "gap_radius_max": "r_g max",
    "gear_ratio_min": "n min",
    "gear_ratio_max": "n max",
    "mass_budget": "m budget",
}
PROGRESS_THRESHOLD = 20
_PARAM_SHORT = {"k_c": "k_c", "knee_amplitude": "knee amp.", "v_max": "V_max"}


def parse_mass_spec(spec: str) -> np.ndarray:
    """``"45"`` → [45]; ``"A:B:STEP"`` → A, A+STEP, …, up to and including B."""
    match = _SPEC.match(spec or "")
    if match is None:
        raise ConfigError(f"--mass {spec!r}: expected a number (45) or A:B:STEP (10:100:5)")
    start_text, stop_text, step_text = match.groups()
    start = float(start_text)
    if stop_text is None:
        masses = np.array([start])
    else:
        stop, step = float(stop_text), float(step_text)
        if not step > 0:
            raise ConfigError(f"--mass {spec!r}: STEP must be > 0")
        if stop < start:
            raise ConfigError(f"--mass {spec!r}: B must not be below A")
        count = math.floor((stop - start) / step + 1e-9) + 1
        if count > MAX_MASSES:
            raise ConfigError(f"--mass {spec!r}: {count} masses is more than {MAX_MASSES}")
        masses = start + step * np.arange(count)
    bad = masses[(masses < MIN_BODY_MASS_KG) | (masses > MAX_BODY_MASS_KG)]
    if bad.size:
        raise ConfigError(
            f"--mass {spec!r}: {bad[0]:g} kg is outside Eq. 2's valid range "
            f"{MIN_BODY_MASS_KG:g}–{MAX_BODY_MASS_KG:g} kg"
        )
    return np.round(masses, 9)


def _pct(margin: float) -> str:
    if not math.isfinite(margin):
        return "n/a"
    pct = 100 * margin
    if abs(pct) < 0.05:
        return "0.0%"
    return f"{pct:+.0f}%" if abs(pct) >= 9.95 else f"{pct:+.1f}%"


def design_table(designs: Sequence[Design]) -> Table:
    kind = "Least-copper-loss" if designs and designs[0].objective == "energy" else "Minimum-mass"
    table = Table(
        title=f"{kind} actuator designs (Eq. 1): value and margin per constraint",
        header_style="bold",
        pad_edge=False,
    )
    for header in (
        "W kg",
        "r_g mm",
        "n",
        "m kg",
        "τ_a,max N·m",
        "ω_max rad/s",
        "Ω_n Hz",
        "τ_b N·m",
        "active",
    ):
        table.add_column(header, justify="left" if header == "active" else "right")
    for d in designs:
        c = d.constraints
        table.add_row(
            f"{d.body_mass_kg:g}",
            f"{d.gap_radius_m * 1e3:.2f}",
            f"{d.gear_ratio:.2f}",
            f"{d.mass_kg:.3f}",
            f"{c['torque'].value:.2f} {_pct(c['torque'].margin)}",
            f"{c['speed'].value:.1f} {_pct(c['speed'].margin)}",
            f"{c['bandwidth'].value:.1f} {_pct(c['bandwidth'].margin)}",
            f"{c['backdrive'].value:.2f} {_pct(c['backdrive'].margin)}",
            ", ".join(_SHORT.get(a, a) for a in d.active) if d.feasible else "INFEASIBLE",
            style=None if d.feasible else "red",
        )
    return table


def sensitivity_table(rows: Sequence[SensitivityRow]) -> Table:
    base = rows[0].design
    table = Table(
        title=f"Sensitivity of the optimum at {base.body_mass_kg:g} kg "
        f"({base.objective} objective)",
        header_style="bold",
        pad_edge=False,
    )
    for header in ("input", "factor", "value", "r_g mm", "n", "m kg", "Δm", "loss J", "active"):
        table.add_column(header, justify="left" if header in ("input", "active") else "right")
    for row in rows:
        d = row.design
        label = _PARAM_SHORT.get(row.parameter, row.parameter)
        unit = PARAMETERS[row.parameter][1] if row.parameter in PARAMETERS else ""
        value = "" if not math.isfinite(row.value) else f"{row.value:.3g} {unit}"
        table.add_row(
            label,
            f"×{row.factor:g}",
            value,
            f"{d.gap_radius_m * 1e3:.2f}",
            f"{d.gear_ratio:.2f}",
            f"{d.mass_kg:.3f}",
            _pct(row.mass_change),
            f"{d.copper_loss_j:.2f}",
            ", ".join(_SHORT.get(a, a) for a in d.active) if d.feasible else "INFEASIBLE",
            style=None if d.feasible else "red",
        )
    return table


def run_sweep(
    masses: np.ndarray, settings: DesignSettings, console: Console
) -> tuple[list[Design], float]:
    started = time.perf_counter()
    grid = evaluate_grid(settings)
    designs: list[Design] = []
    if len(masses) >= PROGRESS_THRESHOLD:
        columns = (
            TextColumn("optimising"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total} masses"),
            TimeElapsedColumn(),
        )
        with Progress(*columns, console=console, transient=True) as progress:
            task = progress.add_task("sweep", total=len(masses))
            for mass in masses:
                designs.append(optimize_mass(float(mass), settings, grid))
                progress.advance(task)
    else:
        designs = [optimize_mass(float(mass), settings, grid) for mass in masses]
    return designs, time.perf_counter() - started


def optimize_command(
    mass: str,
    out: Path | None,
    plot: Path | None,
    emit_actuator: Path | None = None,
    *,
    settings: DesignSettings | None = None,
    console: Console | None = None,
    objective: str | None = None,
    max_actuator_mass_kg: float | None = None,
    sensitivity_table_wanted: bool = False,
    emit_coupling: str = "emulator",
) -> int:
    """Entry point behind ``exo optimize``; returns the process exit code.

    ``objective`` / ``max_actuator_mass_kg`` override those fields of ``settings``;
    ``sensitivity_table_wanted`` adds the sensitivity study (single mass only);
    ``emit_coupling`` picks the k_c written to the actuator file (report.py).
    """
    console = console or Console(emoji=False)
    err = Console(stderr=True, emoji=False, highlight=False)
    try:
        masses = parse_mass_spec(mass)
        settings = settings or DesignSettings()
        if objective is not None or max_actuator_mass_kg is not None:
            settings = replace(
                settings,
                objective=objective or settings.objective,
                max_actuator_mass_kg=(
                    max_actuator_mass_kg
                    if max_actuator_mass_kg is not None
                    else settings.max_actuator_mass_kg
                ),
            )
        if emit_coupling not in ("emulator", "optimizer"):
            raise ConfigError(
                f"--emit-k-c must be 'emulator' or 'optimizer', got {emit_coupling!r}"
            )
    except ConfigError as exc:
        err.print(f"[bold red]error:[/] {exc}")
        return 2
    for flag, wanted in (
        ("--emit-actuator", emit_actuator is not None),
        ("--sensitivity", sensitivity_table_wanted),
    ):
        if wanted and len(masses) != 1:
            err.print(
                f"[bold red]error:[/] {flag} needs a single body mass, "
                f"--mass {mass!r} gives {len(masses)}"
            )
            return 2
    designs, elapsed = run_sweep(masses, settings, console)
    console.print(design_table(designs))
    console.print(
        f"{len(designs)} mass(es) in {elapsed:.3f} s; objective {settings.objective}"
        + (
            f" (actuator ≤ {settings.max_actuator_mass_kg:g} kg)"
            if settings.max_actuator_mass_kg is not None
            else ""
        )
        + f"; k_c = {settings.stiffness:.2f} N·m/rad, K = "
        f"{settings.controller_gain:g} V/(N·m), backdrive metric "
        f"{settings.backdrive_metric}"
    )
    rows = sensitivity(float(masses[0]), settings) if sensitivity_table_wanted else None
    if rows is not None:
        console.print(sensitivity_table(rows))
    try:
        if out is not None:
            payload = results_to_dict(designs, settings, elapsed)
            if rows is not None:
                payload["sensitivity"] = sensitivity_to_dict(rows)
            write_json(out, payload)
            console.print(f"results: {out}")
        if plot is not None:
            plot_results(designs, settings, plot)
            console.print(f"figure: {plot}")
        if emit_actuator is not None:
            if not designs[0].feasible:
                err.print("[bold red]error:[/] no actuator file written: the design is infeasible")
                return 1
            write_json(emit_actuator, actuator_file_dict(designs[0], settings, emit_coupling))
            console.print(f"actuator file: {emit_actuator}")
    except OSError as exc:
        err.print(f"[bold red]error:[/] cannot write output: {exc}")
        return 2
    infeasible = [d for d in designs if not d.feasible]
    for d in infeasible:
        err.print(f"[bold red]infeasible:[/] {d.message}")
    return 1 if infeasible else 0
