"""``exo gait ...``: datasets from scenarios and the synthetic-vs-real comparison figure.

Wired into the ``exo`` app by ``app.add_typer(gait_app, name="gait")`` (deploy/cli.py);
also runnable alone as ``python -m offline.gait.cli``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeRemainingColumn
from rich.table import Table

from exolink.errors import ConfigError

gait_app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    help="Synthetic gait: datasets and calibration against real gait.",
)
console = Console()
err_console = Console(stderr=True)

# Age order, so that the default (young) comes first and sets the r in the panel titles.
REAL_FILES = ("healthy_young.csv", "healthy_middle.csv", "healthy_old.csv")


def parse_seeds(text: str) -> list[int]:
    """``0,1,2`` or ``0-9`` (inclusive) or a mix: ``0-3,7``."""
    seeds: list[int] = []
    try:
        for part in (p.strip() for p in text.split(",")):
            if not part:
                continue
            lo, dash, hi = part.partition("-")
            seeds.extend(range(int(lo), int(hi) + 1) if dash else [int(lo)])
    except ValueError as exc:
        raise ConfigError(f"--seeds {text!r}: use e.g. 0,1,2 or 0-9") from exc
    return seeds


def _fail(message: str) -> typer.Exit:
    err_console.print(f"[bold red]error:[/] {message}")
    return typer.Exit(2)


@gait_app.command()
def generate(
    scenario: Annotated[str, typer.Option(help="Scenario name or YAML path.")],
    out: Annotated[Path, typer.Option(help="Output directory (npz files + manifest.json).")],
    duration: Annotated[
        float | None,
        typer.Option(
            help="Seconds per seed; beyond the scenario's duration the walk continues steadily."
        ),
    ] = None,
    seeds: Annotated[
        str | None, typer.Option(help="Seeds, e.g. 0,1,2 or 0-9 (default: the scenario's seed).")
    ] = None,
    rate: Annotated[float, typer.Option(help="Sample rate [Hz].")] = 500.0,
) -> None:
    """Write training/test sets of a scenario as compressed .npz with a JSON manifest."""
    from gaitsim.datasets import write_dataset

    try:
        seed_list = parse_seeds(seeds) if seeds is not None else None
        started = time.perf_counter()
        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.percentage:>5.1f} %"),
            TimeRemainingColumn(),
            console=console,
            transient=False,
        ) as progress:
            tasks: dict[int, TaskID] = {}

            def report(seed: int, done: int, total: int, stage: str) -> None:
                if seed not in tasks:
                    tasks[seed] = progress.add_task(f"seed {seed}", total=total)
                progress.update(tasks[seed], completed=done, description=f"seed {seed} {stage}")

            manifest_path = write_dataset(
                scenario, out, seed_list, duration, rate, progress=report, command=sys.argv
            )
    except ConfigError as exc:
        raise _fail(str(exc)) from exc
    elapsed = time.perf_counter() - started
    manifest = json.loads(manifest_path.read_text())
    table = Table(
        title=f"dataset {manifest['scenario']['name']} "
        f"({manifest['duration_s']:g} s × {len(manifest['files'])} seeds "
        f"at {manifest['rate_hz']:g} Hz)"
    )
    table.add_column("file")
    table.add_column("samples", justify="right")
    table.add_column("MB", justify="right")
    for entry in manifest["files"]:
        size = (manifest_path.parent / entry["file"]).stat().st_size / 1e6
        table.add_row(entry["file"], f"{entry['samples']:,}", f"{size:.1f}")
    console.print(table)
    console.print(f"manifest: {manifest_path}  ({elapsed:.1f} s)")


@gait_app.command("compare-real")
def compare_real(
    out: Annotated[Path, typer.Option(help="PNG to write.")] = Path("docs/img/gait_vs_real.png"),
    real: Annotated[
        list[Path] | None,
        typer.Option(
            help="Real gait CSV(s) in the gait-real format (repeatable; default healthy_young)."
        ),
    ] = None,
    all_real: Annotated[
        bool, typer.Option("--all", help="Compare with all three gait-real files.")
    ] = False,
    duration: Annotated[float, typer.Option(help="Seconds of synthetic walking.")] = 60.0,
) -> None:
    """Plot synthetic vs real mean gait curves with Pearson r (and the crouch pattern)."""
    from offline.gait.calibration_plot import (
        JOINTS,
        compare,
        gait_real_dir,
        plot_comparison,
    )

    paths = list(real or [])
    if all_real:
        paths += [
            gait_real_dir() / name for name in REAL_FILES if gait_real_dir() / name not in paths
        ]
    for path in paths or [gait_real_dir() / REAL_FILES[0]]:
        if not path.is_file():
            raise _fail(f"real gait file {path} not found (set EXO_SHARED_DIR or use --real)")
    try:
        result = compare(paths or None, duration_s=duration)
    except ConfigError as exc:
        raise _fail(str(exc)) from exc
    written = plot_comparison(result, out)
    table = Table(title="Pearson r of mean curves (RMSE in degrees)")
    table.add_column("model")
    table.add_column("real")
    for joint in JOINTS:
        table.add_column(joint, justify="right")
    for model, per_real in result.table().items():
        for real_name, per_joint in per_real.items():
            table.add_row(
                model,
                real_name,
                *(f"{per_joint[j]['r']:.4f} ({per_joint[j]['rmse_deg']:.1f}°)" for j in JOINTS),
            )
    console.print(table)
    console.print(f"figure: {written}")


if __name__ == "__main__":
    gait_app()
