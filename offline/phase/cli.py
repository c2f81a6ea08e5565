"""``exo phase``: train the gait-phase networks and evaluate every estimator.

exo phase train --model lstm            # reproduces services/phase/weights/lstm.*
exo phase train --model cnn
exo phase train --model lstm --input-set thigh_sagittal   # services/phase/weights/lstm_thigh.*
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
from services.phase.estimators import LEARNED, REGISTRY

phase_app = typer.Typer(no_args_is_help=True, help="Gait-phase estimators: train and evaluate.")
console = Console()
# Every registered estimator, the learned ones first (the order of the summary columns).
ESTIMATORS = (*LEARNED, *(name for name in REGISTRY if name not in LEARNED))
DEFAULT_PLOT = Path(__file__).resolve().parents[2] / "docs" / "img" / "phase_fig8_abrupt_stop.png"


@phase_app.command("train")
def train_cmd(
    model: Annotated[str, typer.Option(help="lstm or cnn")] = "lstm",
    mode: Annotated[
        str, typer.Option(help="single (saved), kfold or loto (scores only)")
    ] = "single",
    trials: Annotated[int, typer.Option(help="synthetic training trials (30 s each)")] = 60,
    max_epochs: Annotated[int, typer.Option(help="upper bound; early stopping ends sooner")] = 1000,
    seed: Annotated[int, typer.Option(help="torch / split seed")] = 0,
    head: Annotated[
        str, typer.Option(help="cossin (default) or phase (paper's RMSE on φ)")
    ] = "cossin",
    input_set: Annotated[str, typer.Option(help="services/phase/features.py INPUT_SETS")] = (
        "thigh_shank_sagittal"
    ),
    window_ms: Annotated[int, typer.Option(help="CNN window: 200 or 100 ms")] = 200,
    startup_every_ms: Annotated[
        int,
        typer.Option(
            help="CNN: also train on start-up windows (first frame repeated, as the live "
            "ring starts) from an anchor every N ms; 0: none"
        ),
    ] = 0,
    k: Annotated[int, typer.Option(help="folds for --mode kfold")] = 10,
    max_folds: Annotated[int | None, typer.Option(help="kfold/loto: stop after N folds")] = None,
    out: Annotated[Path | None, typer.Option(help="bundle path (.npz); default: committed")] = None,
    max_minutes: Annotated[float | None, typer.Option(help="wall-clock cap per training")] = None,
    lr: Annotated[float, typer.Option(help="Adam learning rate")] = 0.01,
    threads: Annotated[int, typer.Option(help="torch threads (1 or 2)")] = 1,
    init: Annotated[
        Path | None, typer.Option(help="fine-tune from this bundle (keeps its normalisation)")
    ] = None,
    real_dir: Annotated[
        Path | None,
        typer.Option(help="loso: directory of gait-real CSVs (default: the shared gait-real)"),
    ] = None,
    real_copies: Annotated[int, typer.Option(help="loso: augmented replays per real file")] = 6,
    held_out: Annotated[
        str | None,
        typer.Option(help="loso: comma list of file stems to train folds for (default: all)"),
    ] = None,
    restarts: Annotated[
        int,
        typer.Option(
            help="single/loso: trainings per model (torch seeds --seed, --seed+1, …; same split), "
            "the lowest validation loss is kept"
        ),
    ] = 1,
    ensemble: Annotated[
        bool,
        typer.Option(
            help="keep every restart and average their outputs (an ensemble of --restarts "
            "networks, best validation loss first)"
        ),
    ] = False,
) -> None:
    """Train a network on seeded synthetic walks (deterministic on CPU).

    ``--mode loso`` trains one model per real recording, on the synthetic corpus plus the
    other recordings, and saves it as ``{model}_loso_{held-out stem}.npz`` in ``--out``
    (a directory; default the committed weights directory)."""
    from offline.phase.train_pipeline import PipelineConfig, run
    from offline.phase.training import TrainConfig
    from services.phase.estimators import bundle_name
    from services.phase.features import FeatureSpec
    from services.phase.model_bundle import default_path

    try:
        if restarts < 1:
            raise ConfigError(f"--restarts must be >= 1, got {restarts}")
        if ensemble and restarts < 2:
            raise ConfigError("--ensemble needs --restarts >= 2")
        spec = FeatureSpec(input_set=input_set)
        window = max(7, round(window_ms * spec.model_rate_hz / 1000.0))
        cfg = TrainConfig(
            model=model,
            head=head,
            max_epochs=max_epochs,
            seed=seed,
            window_frames=window,
            max_minutes=max_minutes,
            lr=lr,
            threads=threads,
            init_from=None if init is None else str(init),
            startup_every_frames=round(startup_every_ms * spec.model_rate_hz / 1000.0),
        )
        real_files: tuple[str, ...] = ()
        if mode == "loso":
            from offline.phase.evaluation import REAL_DIR

            directory = real_dir if real_dir is not None else REAL_DIR
            real_files = tuple(str(p) for p in sorted(directory.glob("*.csv")))
            if len(real_files) < 2:
                raise ConfigError(f"--mode loso needs >= 2 CSV files in {directory}")
        pipe = PipelineConfig(
            n_trials=trials,
            mode=mode,
            k=k,
            max_folds=max_folds,
            real_files=real_files,
            real_copies=real_copies,
            restarts=restarts,
            ensemble=ensemble,
            only_held_out=tuple(s.strip() for s in held_out.split(",")) if held_out else (),
        )
    except ConfigError as exc:
        raise typer.BadParameter(str(exc)) from exc
    name = bundle_name(model, input_set)  # lstm_thigh for --input-set thigh_sagittal
    if mode == "loso":
        target = out if out is not None else default_path(name).parent
    else:
        target = out if out is not None else default_path(name)
    started = time.monotonic()
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}"),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=console) as bar:
        task = bar.add_task(f"{model}: generating {trials} trials", total=max_epochs)

        def on_epoch(epoch: int, train_loss: float, val_loss: float, best: float) -> None:
            bar.update(
                task,
                completed=epoch,
                description=(f"{model} loss {train_loss:.4f} val {val_loss:.4f} best {best:.4f}"),
            )

        def on_fold(i: int, n: int, score: dict[str, object]) -> None:
            if mode == "loso":
                bar.console.print(
                    f"fold {i + 1}/{n}: held out {score['held_out']}, saved "
                    f"{score['path']} after {score['epochs']} epochs "
                    f"({score['train_seconds']} s), validation "
                    f"{score['validation']}, lag {score['output_lag_samples']}"
                )
            else:
                bar.console.print(
                    f"fold {i + 1}/{n}: r={score['pearson_r']:.4f} rmse={score['rmse_pct']:.2f}%"
                )
            bar.reset(task)

        summary = run(
            target if mode in ("single", "loso") else None, cfg, pipe, spec, on_epoch, on_fold
        )
    minutes = (time.monotonic() - started) / 60.0
    if mode == "single":
        card = summary["card"]
        console.print(
            f"saved {target} (+ .json card) after {card['training']['epochs']} epochs, "
            f"{minutes:.1f} min; validation {card['validation_metrics']}; output lag "
            f"{summary['calibration']['output_lag_samples']} samples"
        )
    elif mode == "loso":
        console.print(f"loso: {len(summary['folds'])} folds, {minutes:.1f} min")
    else:
        console.print(
            f"{mode}: mean r = {summary['mean_pearson_r']:.4f}, mean RMSE = "
            f"{summary['mean_rmse_pct']:.2f}% over {len(summary['folds'])} folds, "
            f"{minutes:.1f} min"
        )


@phase_app.command("calibrate")
def calibrate_cmd(
    model: Annotated[str, typer.Option(help="lstm or cnn")] = "lstm",
    weights: Annotated[Path | None, typer.Option(help="bundle (.npz); default: committed")] = None,
    trials: Annotated[
        int, typer.Option(help="first N synthetic training trials of the card to fit on (60: all)")
    ] = 60,
) -> None:
    """Fit a bundle's output lag on its own training data (card) and store it in the card.

    ``exo phase train`` does this itself; this re-fits an existing bundle."""
    from offline.phase.train_pipeline import PipelineConfig, calibrate
    from services.phase.model_bundle import default_path, load_bundle

    path = weights if weights is not None else default_path(model)
    try:
        card = load_bundle(path).card
    except ConfigError as exc:
        raise typer.BadParameter(str(exc)) from exc
    training = card["training"]
    real = card.get("loso", {}).get("real_training_files", [])
    from offline.phase.evaluation import REAL_DIR

    pipe = PipelineConfig(calibrate_trials=trials)
    fit = calibrate(
        path,
        load_bundle(path).spec,
        pipe,
        training["train_trials"],
        [REAL_DIR / f"{stem}.csv" for stem in real],
    )
    console.print(
        f"{path}: output lag {fit['output_lag_samples']} samples "
        f"({fit['output_lag_s'] * 1000:.1f} ms), fitted on {fit['fitted_on']}"
    )


def _parse_estimators(spec: str) -> list[str]:
    names = list(ESTIMATORS) if spec == "all" else [s.strip() for s in spec.split(",")]
    for name in names:
        if name not in ESTIMATORS:
            raise typer.BadParameter(
                f"unknown estimator {name!r}; known: {', '.join(ESTIMATORS)} or all"
            )
    return names


@phase_app.command("eval")
def eval_cmd(
    estimator: Annotated[
        str, typer.Option(help=f"{', '.join(ESTIMATORS)}, a comma list, or all (every one)")
    ] = "all",
    dataset: Annotated[
        str,
        typer.Option(
            help="all, synthetic-all, synthetic-<scenario>, real, or a path (.csv / dir / .npz)"
        ),
    ] = "all",
    seeds: Annotated[str, typer.Option(help="held-out synthetic seeds")] = "101,102,103",
    report: Annotated[Path, typer.Option(help="JSON report")] = Path("runs/phase_eval.json"),
    plot: Annotated[Path | None, typer.Option(help="Fig. 8-style stop plot (abrupt-stop)")] = (
        DEFAULT_PLOT
    ),
    lstm_weights: Annotated[Path | None, typer.Option(help="other LSTM bundle")] = None,
    cnn_weights: Annotated[Path | None, typer.Option(help="other CNN bundle")] = None,
    lstm_thigh_weights: Annotated[
        Path | None, typer.Option(help="other thigh-only LSTM bundle")
    ] = None,
    cnn_thigh_weights: Annotated[Path | None, typer.Option(help="other thigh-only CNN bundle")] = (
        None
    ),
    real_weights: Annotated[
        str,
        typer.Option(
            help="real recordings: 'loso' (each scored by the {model}_loso_{file}.npz that never "
            "saw it) or 'default' (the --lstm/cnn-weights or committed bundles)"
        ),
    ] = "loso",
    loso_dir: Annotated[
        Path | None,
        typer.Option(help="directory of the leave-one-subject-out bundles (default: committed)"),
    ] = None,
    members: Annotated[
        int | None,
        typer.Option(
            help="ensemble bundles: score only their first N networks (1: the single best); "
            "default all"
        ),
    ] = None,
) -> None:
    """Score estimators through their live update() path; write JSON (+ plot).

    Every real-recording figure of the LSTM / CNN comes from a model whose card shows that
    the recording was not in its training data (checked; the report lists the bundle)."""
    from offline.phase.eval_report import plot_stop, summary_rows, write_json
    from offline.phase.evaluation import (
        EVAL_SEEDS,
        REAL_HIP_CLOCK,
        check_never_seen,
        evaluate,
        loso_bundle_path,
        resolve_dataset,
    )
    from services.phase.estimators import create_estimator
    from services.phase.model_bundle import WEIGHTS_DIR, default_path, load_bundle

    names = _parse_estimators(estimator)
    seed_list = [int(s) for s in seeds.split(",") if s.strip()] or list(EVAL_SEEDS)
    # learned estimators without a weights option of their own get their default bundle
    paths: dict[str, Path | None] = {name: None for name in LEARNED}
    paths.update(
        {
            "lstm": lstm_weights,
            "cnn": cnn_weights,
            "lstm_thigh": lstm_thigh_weights,
            "cnn_thigh": cnn_thigh_weights,
        }
    )

    def factory(name: str):  # noqa: ANN202 - a zero-argument estimator factory
        path = paths.get(name)
        return lambda: create_estimator(name, None if path is None else str(path), members)

    if real_weights not in ("loso", "default"):
        raise typer.BadParameter("--real-weights must be loso or default")
    models: dict[str, dict[str, object]] = {}

    def bundle_path(case: str, name: str) -> Path:
        stem = case.removeprefix("gait-real/")
        if real_weights == "loso" and case.startswith("gait-real/"):
            return loso_bundle_path(loso_dir or WEIGHTS_DIR, name, stem)
        path = paths.get(name)
        return Path(path) if path is not None else default_path(name)

    def per_case(case: str, name: str):  # noqa: ANN202 - factory or None
        if name not in LEARNED:
            return None
        path = bundle_path(case, name)
        bundle = load_bundle(path)
        info: dict[str, object] = {"bundle": str(path), "networks": members or len(bundle.members)}
        if case.startswith("gait-real/"):
            info.update(check_never_seen(bundle.card, case.removeprefix("gait-real/")))
        models.setdefault(case, {})[name] = info
        return lambda: create_estimator(name, str(path), members)

    try:
        for name in names:  # fail before minutes of evaluation, not after
            factory(name)()
        cases = resolve_dataset(dataset, seed_list)
        for case in cases:
            for name in names:
                per_case(case.name, name)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc)) from exc
    started = time.monotonic()
    results, traces = evaluate(
        cases,
        {n: factory(n) for n in names},
        on_case=lambda case, est, s: console.print(_case_line(case, est, s)),
        per_case=per_case,
    )
    rows = summary_rows(results, traces, names)
    payload = {
        "format": "exo-phase-eval/1",
        "estimators": names,
        "synthetic_seeds": seed_list,
        "note": (
            "Synthetic cases use held-out seeds (training uses scenario seeds >= 10000). "
            "Each gait-real figure of a network comes from the bundle listed in 'models' "
            "for that case; its model card shows that the file was not in its training "
            "data (leave-one-subject-out: trained on the synthetic corpus plus the other "
            "real files, or synthetic-only). Real files are replayed with IMU signals "
            "synthesised from thigh and shank pitch alone; the replayed hip is timed by "
            "the thighs' crossings, not by the heel-contact labels."
        ),
        "real_replay": {"hip_clock": REAL_HIP_CLOCK},
        "real_weights": real_weights,
        "members": members,
        "models": models,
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


def _case_line(case: str, est: str, s: dict[str, object]) -> str:
    if "skipped" in s:
        return f"{case:28s} {est:13s} skipped: {s['skipped']}"
    line = (
        f"{case:28s} {est:13s} r={_fmt(s['pearson_r'], 4)} rmse={_fmt(s['rmse_pct'], 2)}% "  # type: ignore[arg-type]
        f"stop={_fmt(s['stop_detect_latency_ms'], 0)} ms "  # type: ignore[arg-type]
        f"offset={_fmt(s['phase_offset_pct'], 2)}% wrap={_fmt(s['wrap_offset_ms'], 1)} ms"  # type: ignore[arg-type]
    )
    if "legs_skipped" in s:
        line += f" (not scored: {s['legs_skipped']})"
    return line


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
            if "skipped" in s:
                cells.append(f"skipped: {s['skipped']}")
                continue
            mark = {True: " ✓", False: " ✗"}.get(s.get("meets_target"), "")  # type: ignore[arg-type]
            cells.append(
                f"{_fmt(s['pearson_r'], 4)}{mark} / {_fmt(s['rmse_pct'], 2)} / "  # type: ignore[arg-type]
                f"{_fmt(s['stop_detect_latency_ms'], 0)}"
            )  # type: ignore[arg-type]
        table.add_row(row, *cells)
    console.print(table)
