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
    write_json,
)
from services.optimizer.solver import Design, evaluate_grid, optimize_mass

_NUMBER = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
_SPEC = re.compile(rf"^\s*({_NUMBER})\s*(?::\s*({_NUMBER})\s*:\s*({_NUMBER})\s*)?$")
MAX_MASSES = 10_000
# Table-only labels for the active set, matching the column headers (JSON keeps the names).
_SHORT = {"torque": "τ_a", "speed": "ω", "bandwidth": "Ω_n", "backdrive": "τ_b",
          "gap_radius_min": "r_g min", "gap_radius_max": "r_g max", "gear_ratio_min": "n min",
          "gear_ratio_max": "n max"}
PROGRESS_THRESHOLD = 20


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
        raise ConfigError(f"--mass {spec!r}: {bad[0]:g} kg is outside Eq. 2's valid range "
                          f"{MIN_BODY_MASS_KG:g}–{MAX_BODY_MASS_KG:g} kg")
    return np.round(masses, 9)


def _pct(margin: float) -> str:
    if not math.isfinite(margin):
        return "n/a"
    pct = 100 * margin
    if abs(pct) < 0.05:
        return "0.0%"
    return f"{pct:+.0f}%" if abs(pct) >= 9.95 else f"{pct:+.1f}%"


def design_table(designs: Sequence[Design]) -> Table:
    table = Table(title="Minimum-mass actuator designs (Eq. 1): value and margin per constraint",
                  header_style="bold", pad_edge=False)
    for header in ("W kg", "r_g mm", "n", "m kg", "τ_a,max N·m", "ω_max rad/s", "Ω_n Hz",
                   "τ_b N·m", "active"):
        table.add_column(header, justify="left" if header == "active" else "right")
    for d in designs:
        c = d.constraints
        table.add_row(
            f"{d.body_mass_kg:g}", f"{d.gap_radius_m * 1e3:.2f}", f"{d.gear_ratio:.2f}",
            f"{d.mass_kg:.3f}",
            f"{c['torque'].value:.2f} {_pct(c['torque'].margin)}",
            f"{c['speed'].value:.1f} {_pct(c['speed'].margin)}",
            f"{c['bandwidth'].value:.1f} {_pct(c['bandwidth'].margin)}",
            f"{c['backdrive'].value:.2f} {_pct(c['backdrive'].margin)}",
            ", ".join(_SHORT.get(a, a) for a in d.active) if d.feasible else "INFEASIBLE",
            style=None if d.feasible else "red",
        )
    return table


def run_sweep(masses: np.ndarray, settings: DesignSettings,
              console: Console) -> tuple[list[Design], float]:
    started = time.perf_counter()
    grid = evaluate_grid(settings)
    designs: list[Design] = []
    if len(masses) >= PROGRESS_THRESHOLD:
        columns = (TextColumn("optimising"), BarColumn(), TextColumn("{task.completed}/"
                   "{task.total} masses"), TimeElapsedColumn())
        with Progress(*columns, console=console, transient=True) as progress:
            task = progress.add_task("sweep", total=len(masses))
            for mass in masses:
                designs.append(optimize_mass(float(mass), settings, grid))
                progress.advance(task)
    else:
        designs = [optimize_mass(float(mass), settings, grid) for mass in masses]
    return designs, time.perf_counter() - started


def optimize_command(mass: str, out: Path | None, plot: Path | None,
                     emit_actuator: Path | None = None, *,
                     settings: DesignSettings | None = None,
                     console: Console | None = None) -> int:
    """Entry point behind ``exo optimize``; returns the process exit code."""
    console = console or Console(emoji=False)
    err = Console(stderr=True, emoji=False, highlight=False)
    try:
        masses = parse_mass_spec(mass)
    except ConfigError as exc:
        err.print(f"[bold red]error:[/] {exc}")
        return 2
    if emit_actuator is not None and len(masses) != 1:
        err.print(f"[bold red]error:[/] --emit-actuator needs a single body mass, "
                  f"--mass {mass!r} gives {len(masses)}")
        return 2
    settings = settings or DesignSettings()
    designs, elapsed = run_sweep(masses, settings, console)
    console.print(design_table(designs))
    console.print(f"{len(designs)} mass(es) in {elapsed:.3f} s; k_c = {settings.stiffness:.2f} "
                  f"N·m/rad, K = {settings.controller_gain:g} V/(N·m), backdrive metric "
                  f"{settings.backdrive_metric}")
    try:
        if out is not None:
            write_json(out, results_to_dict(designs, settings, elapsed))
            console.print(f"results: {out}")
        if plot is not None:
            plot_results(designs, settings, plot)
            console.print(f"figure: {plot}")
        if emit_actuator is not None:
            if not designs[0].feasible:
                err.print("[bold red]error:[/] no actuator file written: the design is "
                          "infeasible")
                return 1
            write_json(emit_actuator, actuator_file_dict(designs[0], settings))
            console.print(f"actuator file: {emit_actuator}")
    except OSError as exc:
        err.print(f"[bold red]error:[/] cannot write output: {exc}")
        return 2
    infeasible = [d for d in designs if not d.feasible]
    for d in infeasible:
        err.print(f"[bold red]infeasible:[/] {d.message}")
    return 1 if infeasible else 0
