"""The ``exo`` command line (CONTRACTS.md)."""

from __future__ import annotations

import importlib
import json
import logging
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from deploy.launch.rt_throttling import RtThrottlingMode
from deploy.profiling import run_profiled
from exolink.config import load_config
from exolink.errors import ConfigError, ExoError
from exolink.node import configure_logging
from exolink.scenario import list_builtin

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Control middleware for a pediatric knee exoskeleton.",
)
scenario_app = typer.Typer(no_args_is_help=True, help="Built-in and custom scenarios.")
app.add_typer(scenario_app, name="scenario")
console = Console()
# soft_wrap: paths in messages must stay copy-pasteable, never broken across lines.
err_console = Console(stderr=True, soft_wrap=True)

# Service name → module with ``main(config) -> int``; imported lazily so that one
# service's dependencies never slow down or break another's start-up.
SERVICES: dict[str, str] = {
    "imu_bridge": "services.imu_bridge.node",
    "phase": "services.phase.node",
    "torque": "services.torque.node",
    "motor_emul": "services.motor_emul.node",
    "optimizer": "services.optimizer.node",
}

RtThrottlingOption = Annotated[
    RtThrottlingMode,
    typer.Option(
        "--rt-throttling",
        help="'off' lifts the kernel's real-time runtime limit (needs root) for the run and "
        "restores it after; where the real-time chain reaches the limit, the kernel freezes "
        "every real-time thread for up to 50 ms (docs/torque.md, 'Host setup').",
    ),
]
ConfigOption = Annotated[Path | None, typer.Option("--config", help="YAML config file.")]
SetOption = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a config value, e.g. --set torque.kp=0.8 (repeatable)."),
]


def _fail(message: str, code: int = 2) -> typer.Exit:
    err_console.print(f"[bold red]error:[/] {message}")
    return typer.Exit(code)


@app.command()
def run(
    name: Annotated[str, typer.Argument(help=f"Service: {', '.join(SERVICES)}.")],
    config: ConfigOption = None,
    set_: SetOption = None,
) -> None:
    """Run one service alone as its own process."""
    if name not in SERVICES:
        raise _fail(f"unknown service {name!r}; choose one of {', '.join(SERVICES)}")
    try:
        cfg = load_config(config, set_ or [])
    except ConfigError as exc:
        raise _fail(str(exc)) from exc
    configure_logging(name)
    module = importlib.import_module(SERVICES[name])
    try:
        code = run_profiled(name, module.main, cfg)
    except ExoError as exc:
        logging.getLogger(f"exo.{name}").error("%s failed: %s", name, exc)
        raise typer.Exit(1) from exc
    raise typer.Exit(code)


@app.command()
def up(
    scenario: Annotated[str, typer.Option(help="Scenario name or YAML path.")] = "walk-1.0",
    duration: Annotated[float | None, typer.Option(help="Seconds of IMU stream.")] = None,
    report: Annotated[Path | None, typer.Option(help="Where to write the report JSON.")] = None,
    rerun_save: Annotated[
        Path | None, typer.Option("--rerun-save", help="Save a rerun recording (.rrd).")
    ] = None,
    config: ConfigOption = None,
    set_: SetOption = None,
    run_dir: Annotated[Path | None, typer.Option(help="Directory for logs and stats.")] = None,
    record: Annotated[
        Path | None,
        typer.Option("--record", help="Record every topic and CAN frame into this MCAP file."),
    ] = None,
    rerun: Annotated[
        bool,
        typer.Option(
            "--rerun",
            help="Stream the dashboard live to a rerun viewer on 127.0.0.1 "
            "(start it with `rerun --bind 127.0.0.1`).",
        ),
    ] = False,
    rt_throttling: RtThrottlingOption = RtThrottlingMode.KEEP,
    pin_cpus: Annotated[
        bool,
        typer.Option(
            "--pin-cpus/--no-pin-cpus",
            help="Pin each process to the CPUs topology.yaml gives it (where the host has "
            "them); --no-pin-cpus lets the OS place them.",
        ),
    ] = True,
    device: Annotated[
        str | None,
        typer.Option(
            help="The exoskeleton's name: every Zenoh key is exo/{device}/... "
            "(config run.device, default exo1).",
        ),
    ] = None,
    uplink: Annotated[
        str | None,
        typer.Option(
            help="Also link the stack to a remote Zenoh router (a station), e.g. "
            "tcp/10.77.0.1:7447, through a router process of its own (docs/fleet.md).",
        ),
    ] = None,
    uplink_identity: Annotated[
        Path | None,
        typer.Option(
            help="The identity the uplink presents to that router: JSON with user, "
            "password and, for a tls/ endpoint, root_ca (exo fleet up writes one).",
        ),
    ] = None,
) -> None:
    """Start every service as its own process, run the scenario, stop, write the report."""
    from deploy.launch.stack import UpOptions
    from deploy.launch.up import up as bring_up

    configure_logging("launcher")
    options = UpOptions(
        scenario=scenario,
        duration_s=duration,
        report=report,
        rerun_save=rerun_save,
        config=config,
        overrides=[*(set_ or []), *([f"run.device={device}"] if device is not None else [])],
        run_dir=run_dir,
        record=record,
        rerun=rerun,
        rt_throttling=rt_throttling.value,
        pin_cpus=pin_cpus,
        uplink=uplink,
        uplink_identity=uplink_identity,
    )
    try:
        result, code = bring_up(options)
    except ExoError as exc:
        raise _fail(str(exc), 1) from exc
    _print_summary(result)
    raise typer.Exit(code)


def _fmt(value: object, spec: str = ".3f") -> str:
    return "—" if value is None else format(value, spec) if isinstance(value, float) else str(value)


def _print_summary(report: dict) -> None:
    table = Table(title=f"exo up — {report['scenario']} ({_fmt(report['duration_s'], '.1f')} s)")
    table.add_column("metric")
    table.add_column("value", justify="right")
    services = ", ".join(f"{n}={s['exit_code']}" for n, s in report["services"].items())
    rows = [
        ("services (exit codes)", services),
        ("phase estimator", report["phase"]["estimator"]),
        ("phase Pearson r", _fmt(report["phase"]["pearson_r"])),
        ("phase circular RMSE [%]", _fmt(report["phase"]["rmse_pct"], ".2f")),
        ("stop detection latency [ms]", _fmt(report["phase"]["stop_detect_latency_ms"], ".0f")),
        (
            "torque tracking error [% of peak]",
            _fmt(report["torque"]["rms_error_pct_of_peak"], ".2f"),
        ),
        ("peak desired torque [N m]", _fmt(report["torque"]["peak_desired_nm"], ".2f")),
        (
            "IMU→CAN latency p50 / p99 [ms]",
            f"{_fmt(report['latency_ms']['imu_to_can_p50'], '.2f')} / "
            f"{_fmt(report['latency_ms']['imu_to_can_p99'], '.2f')}",
        ),
        (
            "CAN commands / replies / timeouts",
            f"{report['can']['commands_sent']} / {report['can']['replies_received']} / "
            f"{report['can']['timeouts']}",
        ),
        (
            "messages dropped / malformed",
            f"{report['messages']['dropped']} / {report['messages']['malformed']}",
        ),
    ]
    for name, value in rows:
        table.add_row(name, value)
    console.print(table)
    if report.get("aborted"):
        err_console.print(f"[bold red]run aborted:[/] {report['aborted']}")
    console.print(f"report: {report['paths']['report']}", soft_wrap=True)
    if report["paths"].get("recording"):
        rec = report.get("recording") or {}
        console.print(
            f"recording: {report['paths']['recording']} "
            f"({rec.get('messages')} messages, {rec.get('sequence_gaps')} sequence "
            "gaps)",
            soft_wrap=True,
        )
    if report["paths"].get("rerun"):
        console.print(f"rerun recording: {report['paths']['rerun']}", soft_wrap=True)
    console.print(f"logs: {report['paths']['logs']}", soft_wrap=True)


@scenario_app.command("list")
def scenario_list() -> None:
    """Names and one-line descriptions of the built-in scenarios."""
    table = Table(title="built-in scenarios")
    table.add_column("name")
    table.add_column("duration [s]", justify="right")
    table.add_column("description")
    for scenario in list_builtin():
        table.add_row(scenario.name, f"{scenario.duration_s:g}", scenario.description)
    console.print(table)


@app.command()
def optimize(
    mass: Annotated[str, typer.Option(help="Body mass in kg: 45, or a sweep A:B:STEP.")],
    out: Annotated[Path | None, typer.Option(help="Write the results JSON here.")] = None,
    plot: Annotated[Path | None, typer.Option(help="Write a figure (PNG) here.")] = None,
    emit_actuator: Annotated[
        Path | None,
        typer.Option("--emit-actuator", help="Write the optimal design as an actuator file."),
    ] = None,
    objective: Annotated[
        str, typer.Option(help="mass (the paper's) or energy (copper loss per gait cycle).")
    ] = "mass",
    max_actuator_mass: Annotated[
        float | None,
        typer.Option(
            "--max-actuator-mass",
            help="Actuator mass budget in kg (needed to make --objective energy useful).",
        ),
    ] = None,
    sensitivity: Annotated[
        bool,
        typer.Option("--sensitivity", help="Also vary k_c, knee amplitude and V_max by ±20 %."),
    ] = False,
    emit_k_c: Annotated[
        str,
        typer.Option(
            "--emit-k-c",
            help="k_c in the actuator file: emulator (172, default) or "
            "optimizer (the Eq. 8 calibration).",
        ),
    ] = "emulator",
    actuator_profile: Annotated[
        str | None,
        typer.Option(
            "--actuator-profile",
            help="Reference motor from an actuator profile (table3, zhang2023-measured, "
            "or a file) instead of Table 3.",
        ),
    ] = None,
    backdrive_model: Annotated[
        str,
        typer.Option(
            "--backdrive-model",
            help="paper (Eq. 9, terminals shorted) or emulator (winding open, as the "
            "emulator and the power-off measurement).",
        ),
    ] = "paper",
) -> None:
    """Actuator optimisation: lightest motor and gear ratio meeting Eq. 1's constraints."""
    from exolink.actuator_profile import load_profile
    from exolink.errors import ConfigError
    from services.optimizer.cli import optimize_command
    from services.optimizer.constraints import DesignSettings
    from services.optimizer.model import TABLE3_MOTOR, motor_from_profile

    try:
        motor = (
            motor_from_profile(load_profile(actuator_profile).parameters)
            if actuator_profile
            else TABLE3_MOTOR
        )
        settings = DesignSettings(motor=motor, backdrive_model=backdrive_model)  # type: ignore[arg-type]
    except ConfigError as exc:
        Console(stderr=True).print(f"[bold red]error:[/] {exc}")
        raise typer.Exit(2) from None
    raise typer.Exit(
        optimize_command(
            mass,
            out,
            plot,
            emit_actuator,
            settings=settings,
            objective=objective,
            max_actuator_mass_kg=max_actuator_mass,
            sensitivity_table_wanted=sensitivity,
            emit_coupling=emit_k_c,
        )
    )


@app.command()
def bench(
    out: Annotated[Path, typer.Option(help="Write the benchmark JSON here.")] = Path("bench.json"),
    quick: Annotated[bool, typer.Option(help="Fewer iterations (smoke run).")] = False,
    rt_throttling: RtThrottlingOption = RtThrottlingMode.KEEP,
) -> None:
    """The benchmark suite: codec, messages, estimators, emulator, optimizer, full chain."""
    from deploy.bench.output import write_json
    from deploy.bench.suite import run_benchmarks

    results = run_benchmarks(quick=quick, console=console, rt_throttling=rt_throttling.value)
    write_json(results, out)
    console.print(f"benchmarks written to {out}")


@app.command()
def fuzz(
    cases: Annotated[int, typer.Option(min=1, help="Inputs per target.")] = 10_000,
    target: Annotated[
        list[str] | None,
        typer.Option("--target", help="Only this target (repeatable); default: every one."),
    ] = None,
    seed: Annotated[int, typer.Option(help="Random seed: the same seed, the same inputs.")] = 0,
    out: Annotated[Path | None, typer.Option(help="Write the results JSON here.")] = None,
) -> None:
    """Feed every decoder and parser that takes outside bytes hostile input (deploy/fuzz.py).

    Exit code 1 if any input crashed a target, hung it, or made the motor move outside
    ASSIST; each finding is printed with its input in hex, to become a regression test.
    """
    import logging

    from rich.progress import Progress

    from deploy.fuzz import TARGETS, run_target

    names = list(target or TARGETS)
    unknown = [n for n in names if n not in TARGETS]
    if unknown:
        raise _fail(f"unknown fuzz target(s) {', '.join(unknown)}; known: {', '.join(TARGETS)}")
    logging.disable(logging.WARNING)  # the targets log every input they drop
    results = []
    with Progress(console=console, transient=True) as progress:
        for name in names:
            task = progress.add_task(name, total=cases)
            results.append(
                run_target(
                    TARGETS[name], cases, seed, lambda n, task=task: progress.advance(task, n)
                )
            )
    logging.disable(logging.NOTSET)
    table = Table(title=f"exo fuzz — {cases} inputs per target, seed {seed}")
    for column in ("target", "inputs", "refused", "crashes", "hangs", "slowest ms", "s"):
        table.add_column(column, justify="left" if column == "target" else "right")
    for r in results:
        style = None if r.ok else "bold red"
        table.add_row(
            r.name,
            str(r.cases),
            str(r.rejected),
            str(r.crashes),
            str(r.hangs),
            f"{r.slowest_ms:.1f}",
            f"{r.seconds:.1f}",
            style=style,
        )
    console.print(table)
    console.print("; ".join(f"{r.name}: {r.what}" for r in results), soft_wrap=True)
    for r in results:
        for finding in r.findings:
            console.print(
                f"[red]{r.name}[/]: {finding['kind']}: {finding['message']}\n"
                f"  input: {finding['input_hex'][:400]}",
                soft_wrap=True,
            )
    if out is not None:
        out.write_text(
            json.dumps(
                {
                    "cases": cases,
                    "seed": seed,
                    "targets": [
                        {**{k: v for k, v in vars(r).items()}, "ok": r.ok} for r in results
                    ],
                },
                indent=2,
            )
        )
        console.print(f"results written to {out}")
    raise typer.Exit(0 if all(r.ok for r in results) else 1)


def _register_subcommands(argv: list[str]) -> None:
    # A service process (`exo run NAME`, what the launcher starts) uses none of the tool
    # groups; importing them (cantools, the recording stack, plotting) cost every service
    # a few tenths of a second of CPU at each start (docs/performance.md).
    if len(argv) > 1 and argv[1] == "run":
        return
    from deploy.can_tools import can_app
    from deploy.compose.provision import compose_app
    from deploy.evaluation.cli import eval_app
    from deploy.fleet.cli import fleet_app
    from deploy.torque_cli import torque_app
    from offline.gait.cli import gait_app
    from offline.motor_emul.cli import emulator_app
    from offline.phase.cli import phase_app

    app.add_typer(gait_app, name="gait", help="Gait datasets and calibration against real data.")
    app.add_typer(can_app, name="can", help="CAN bus tools (decoded live view).")
    app.add_typer(eval_app, name="eval", help="System evaluations: torque tracking at four speeds.")
    app.add_typer(torque_app, name="torque", help="Enable, disable or reset a running torque loop.")
    app.add_typer(phase_app, name="phase", help="Gait-phase estimators: train, evaluate.")
    app.add_typer(compose_app, name="compose", help="The docker-compose bring-up's secrets.")
    app.add_typer(fleet_app, name="fleet", help="A clinic on one machine: exo hosts, a station.")
    app.add_typer(
        emulator_app, name="emulator", help="Actuator profiles: list, characterise, calibrate."
    )
    from deploy.recording.cli import register as register_recording

    register_recording(app)


_register_subcommands(sys.argv)


def main() -> None:
    try:
        app()
    except ConfigError as exc:
        err_console.print(f"[bold red]error:[/] {exc}")
        sys.exit(2)


if __name__ == "__main__":
    main()
