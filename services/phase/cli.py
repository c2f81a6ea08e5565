"""``exo phase``: train the gait-phase networks and evaluate every estimator.

    exo phase train --model lstm            # reproduces services/phase/weights/lstm.*
    exo phase train --model cnn
    exo phase train --model lstm --mode kfold    # k = 10 CV figure (not saved)
    exo phase eval --estimator all --dataset all --report runs/phase_eval.json
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from exolink.errors import ConfigError

phase_app = typer.Typer(no_args_is_help=True, help="Gait-phase estimators: train and evaluate.")
console = Console()
ESTIMATORS = ("lstm", "cnn", "oscillator", "stride_timer")
DEFAULT_PLOT = Path(__file__).resolve().parents[2] / "docs" / "img" / "phase_fig8_abrupt_stop.png"


@phase_app.command("train")
def train_cmd(
    model: Annotated[str, typer.Option(help="lstm or cnn")] = "lstm",
    mode: Annotated[str, typer.Option(
        help="single (saved), kfold or loto (scores only)")] = "single",
    trials: Annotated[int, typer.Option(help="synthetic training trials (30 s each)")] = 60,
    max_epochs: Annotated[int, typer.Option(help="upper bound; early stopping ends sooner")] = 1000,
    seed: Annotated[int, typer.Option(help="torch / split seed")] = 0,
    head: Annotated[str, typer.Option(
        help="cossin (default) or phase (paper's RMSE on φ)")] = "cossin",
    input_set: Annotated[str, typer.Option(help="services/phase/features.py INPUT_SETS")] = (
        "thigh_shank_sagittal"),
    window_ms: Annotated[int, typer.Option(help="CNN window: 200 or 100 ms")] = 200,
    k: Annotated[int, typer.Option(help="folds for --mode kfold")] = 10,
    max_folds: Annotated[int | None, typer.Option(help="kfold/loto: stop after N folds")] = None,
    out: Annotated[Path | None, typer.Option(help="bundle path (.npz); default: committed")] = None,
    max_minutes: Annotated[float | None, typer.Option(help="wall-clock cap per training")] = None,
) -> None:
    """Train a network on seeded synthetic walks (deterministic on CPU)."""
    from services.phase.features import FeatureSpec
    from services.phase.model_bundle import default_path
    from services.phase.train_pipeline import PipelineConfig, run
    from services.phase.training import TrainConfig

    try:
        spec = FeatureSpec(input_set=input_set)
        window = max(7, round(window_ms * spec.model_rate_hz / 1000.0))
        cfg = TrainConfig(model=model, head=head, max_epochs=max_epochs, seed=seed,
                          window_frames=window, max_minutes=max_minutes)
        pipe = PipelineConfig(n_trials=trials, mode=mode, k=k, max_folds=max_folds)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc)) from exc
    target = out if out is not None else default_path(model)
    started = time.monotonic()
    columns = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}"),
               TimeElapsedColumn())
    with Progress(*columns, console=console) as bar:
        task = bar.add_task(f"{model}: generating {trials} trials", total=max_epochs)

        def on_epoch(epoch: int, train_loss: float, val_loss: float, best: float) -> None:
            bar.update(task, completed=epoch, description=(
                f"{model} loss {train_loss:.4f} val {val_loss:.4f} best {best:.4f}"))

        def on_fold(i: int, n: int, score: dict[str, object]) -> None:
            bar.console.print(f"fold {i + 1}/{n}: r={score['pearson_r']:.4f} "
                              f"rmse={score['rmse_pct']:.2f}%")
            bar.reset(task)

        summary = run(target if mode == "single" else None, cfg, pipe, spec, on_epoch, on_fold)
    minutes = (time.monotonic() - started) / 60.0
    if mode == "single":
        card = summary["card"]
        console.print(f"saved {target} (+ .json card) after {card['training']['epochs']} epochs, "
                      f"{minutes:.1f} min; validation {card['validation_metrics']}")
    else:
        console.print(f"{mode}: mean r = {summary['mean_pearson_r']:.4f}, mean RMSE = "
                      f"{summary['mean_rmse_pct']:.2f}% over {len(summary['folds'])} folds, "
                      f"{minutes:.1f} min")


def _parse_estimators(spec: str) -> list[str]:
    names = list(ESTIMATORS) if spec == "all" else [s.strip() for s in spec.split(",")]
    for name in names:
        if name not in ESTIMATORS:
            raise typer.BadParameter(f"unknown estimator {name!r}; known: {ESTIMATORS} or all")
    return names


@phase_app.command("eval")
def eval_cmd(
    estimator: Annotated[str, typer.Option(help="lstm, cnn, oscillator, stride_timer, a "
                                                "comma list, or all")] = "all",
    dataset: Annotated[str, typer.Option(help="all, synthetic-all, synthetic-<scenario>, real, "
                                              "or a path (.csv / dir / .npz)")] = "all",
    seeds: Annotated[str, typer.Option(help="held-out synthetic seeds")] = "101,102,103",
    report: Annotated[Path, typer.Option(help="JSON report")] = Path("runs/phase_eval.json"),
    plot: Annotated[Path | None, typer.Option(help="Fig. 8-style stop plot (abrupt-stop)")] = (
        DEFAULT_PLOT),
    lstm_weights: Annotated[Path | None, typer.Option(help="other LSTM bundle")] = None,
    cnn_weights: Annotated[Path | None, typer.Option(help="other CNN bundle")] = None,
) -> None:
    """Score estimators through their live update() path; write JSON (+ plot)."""
    from services.phase.estimators import create_estimator
    from services.phase.eval_report import plot_stop, summary_rows, write_json
    from services.phase.evaluation import EVAL_SEEDS, evaluate, resolve_dataset

    names = _parse_estimators(estimator)
    seed_list = [int(s) for s in seeds.split(",") if s.strip()] or list(EVAL_SEEDS)
    paths = {"lstm": lstm_weights, "cnn": cnn_weights}

    def factory(name: str):  # noqa: ANN202 - a zero-argument estimator factory
        path = paths.get(name)
        return lambda: create_estimator(name, None if path is None else str(path))

    try:
        for name in names:  # fail before minutes of evaluation, not after
            factory(name)()
        cases = resolve_dataset(dataset, seed_list)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc)) from exc
    started = time.monotonic()
    results, traces = evaluate(
        cases, {n: factory(n) for n in names},
        on_case=lambda case, est, s: console.print(
            f"{case:28s} {est:13s} r={_fmt(s['pearson_r'], 4)} rmse={_fmt(s['rmse_pct'], 2)}% "
            f"stop={_fmt(s['stop_detect_latency_ms'], 0)} ms"))
    rows = summary_rows(results, traces, names)
    payload = {
        "format": "exo-phase-eval/1",
        "estimators": names,
        "synthetic_seeds": seed_list,
        "note": ("Synthetic cases use held-out seeds (training uses scenario seeds >= 10000). "
                 "gait-real files were never used in training or tuning of the networks."),
        "summary": rows,
        "cases": results,
        "seconds": round(time.monotonic() - started, 1),
    }
    write_json(report, payload)
    if plot is not None and "abrupt-stop" in traces:
        plot_stop(plot, traces["abrupt-stop"])
        console.print(f"plot: {plot}")
    _print_summary(rows, names)
    console.print(f"report: {report}")


def _fmt(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _print_summary(rows: dict[str, dict[str, dict[str, object]]], names: list[str]) -> None:
    table = Table(title="Gait-phase estimators: Pearson r / circular RMSE % / stop latency ms")
    table.add_column("case")
    for name in names:
        table.add_column(name)
    for row, per in rows.items():
        cells = []
        for name in names:
            s = per.get(name)
            if s is None:
                cells.append("-")
                continue
            mark = {True: " ✓", False: " ✗"}.get(s.get("meets_target"), "")  # type: ignore[arg-type]
            cells.append(f"{_fmt(s['pearson_r'], 4)}{mark} / {_fmt(s['rmse_pct'], 2)} / "  # type: ignore[arg-type]
                         f"{_fmt(s['stop_detect_latency_ms'], 0)}")  # type: ignore[arg-type]
        table.add_row(row, *cells)
    console.print(table)
