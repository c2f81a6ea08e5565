"""``exo eval``: system-level evaluations that bring the stack up and write a figure."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from deploy.launch.rt_throttling import RtThrottlingMode
from exolink.errors import ExoError

eval_app = typer.Typer(no_args_is_help=True, help="System-level evaluations (figures + JSON).")
console = Console()


@eval_app.command("torque")
def torque(
    out: Annotated[Path, typer.Option(help="Directory for the runs, JSON and figure.")] = Path(
        "runs/eval-torque"
    ),
    estimator: Annotated[str, typer.Option(help="Phase estimator of the runs.")] = "lstm",
    duration: Annotated[float, typer.Option(help="Seconds of walking per speed.")] = 20.0,
    speeds: Annotated[str, typer.Option(help="Comma-separated speeds in m/s.")] = (
        "0.5,1.0,1.5,2.0"
    ),
    bench: Annotated[bool, typer.Option(help="Also measure bandwidth and backdrive.")] = True,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="Config override for every run (repeatable).")
    ] = None,
    rt_throttling: Annotated[
        RtThrottlingMode,
        typer.Option(
            "--rt-throttling",
            help="As `exo up --rt-throttling`: 'off' lifts the kernel's real-time limit for "
            "the runs (needs root).",
        ),
    ] = RtThrottlingMode.KEEP,
) -> None:
    """Tracking error (Eq. 14) at four speeds in the distributed loop, next to the paper's
    Fig. 9B, plus the closed-loop bandwidth at 16 N m and the backdrive torque."""
    from deploy.evaluation.torque import evaluate

    try:
        speed_list = [float(s) for s in speeds.split(",") if s.strip()]
    except ValueError as exc:
        raise typer.BadParameter(f"--speeds must be numbers, got {speeds!r}") from exc
    try:
        table = evaluate(
            out,
            speeds=speed_list,
            estimator=estimator,
            duration_s=duration,
            overrides=set_ or [],
            bench=bench,
            rt_throttling=rt_throttling.value,
            progress=lambda m: console.print(f"[bold]eval[/] {m}"),
        )
    except ExoError as exc:
        console.print(f"[bold red]error:[/] {exc}")
        raise typer.Exit(2) from exc
    view = Table(title=f"torque tracking, {estimator} estimator ({duration:g} s per speed)")
    for column in (
        "speed [m/s]",
        "this stack [%]",
        "paper [%]",
        "≤ 3 %",
        "phase r",
        "IMU→CAN p99 [ms]",
    ):
        view.add_column(column, justify="right")
    for row in table["speeds"]:
        err = row["rms_error_pct_of_peak"]
        view.add_row(
            f"{row['speed_mps']:.1f}",
            "—" if err is None else f"{err:.2f}",
            f"{row['paper_pct']:.1f}",
            "FAULT" if row.get("faults") else "yes" if row["meets_3pct"] else "no",
            "—" if row["phase_pearson_r"] is None else f"{row['phase_pearson_r']:.3f}",
            "—" if row["imu_to_can_p99_ms"] is None else f"{row['imu_to_can_p99_ms']:.1f}",
        )
    console.print(view)
    for row in table["speeds"]:
        for fault in row.get("faults", []):
            console.print(
                f"[bold red]{row['speed_mps']:.1f} m/s: FAULT[/] ({fault}); its tracking "
                "covers only the time before"
            )
    if "bandwidth" in table:
        bw = table["bandwidth"]
        console.print(
            f"closed-loop bandwidth at 16 N m: {bw['bandwidth_hz']:.1f} Hz "
            f"({bw['with_wearing_rate_limit_hz']:.1f} Hz under the wearing rate "
            f"limit); backdrive {bw['backdrive_rms_nm_at_1mps']:.2f} N m RMS"
        )
    console.print(f"table: {out / 'torque_eval.json'}", soft_wrap=True)
    console.print(f"figure: {table['figure']}", soft_wrap=True)
