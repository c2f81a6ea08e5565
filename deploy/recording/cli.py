"""The recording commands: ``exo record``, ``recover``, ``check``, ``replay``, ``trace``,
``convert`` and ``dashboard``. deploy/cli.py registers them on the ``exo`` app.

Every command that joins a running stack takes ``--connect tcp/127.0.0.1:PORT``
(repeatable; ``exo up`` prints its monitor endpoint) and optionally ``--listen``;
the Zenoh config is built by the project's helpers, multicast scouting off.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from exolink import keys
from exolink.access import CREDENTIALS_FILE, read_password, tls_root_ca
from exolink.config import ExoConfig, ZenohConfig, load_config
from exolink.errors import ConfigError, ExoError
from exolink.node import configure_logging

console = Console()
err_console = Console(stderr=True, soft_wrap=True)

ConfigOption = Annotated[Path | None, typer.Option("--config", help="YAML config file.")]
SetOption = Annotated[
    list[str] | None,
    typer.Option(
        "--set", help="Override a config value, e.g. --set can.channel=ws://127.0.0.1:54701/."
    ),
]
ConnectOption = Annotated[
    list[str] | None,
    typer.Option(
        "--connect", help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)."
    ),
]
ListenOption = Annotated[
    list[str] | None,
    typer.Option(
        "--listen", help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7448 (repeatable)."
    ),
]


def _fail(message: str, code: int = 2) -> typer.Exit:
    err_console.print(f"[bold red]error:[/] {message}")
    return typer.Exit(code)


RunDirOption = Annotated[
    Path | None,
    typer.Option(
        "--run-dir",
        help="Run dir of the exo up to join: its credentials give this command "
        "its read-only identity (needed when the run has access control).",
    ),
]


DeviceFilterOption = Annotated[
    str | None,
    typer.Option(
        "--device",
        help="Only this exoskeleton's topics (run.device); default: every device in it.",
    ),
]


def _device_filter(device: str | None) -> str | None:
    if device is None or device == keys.ANY_DEVICE:
        return None
    try:
        return keys.check_device(device)
    except ValueError as exc:
        raise _fail(str(exc)) from exc


def build_config(
    config: Path | None,
    overrides: list[str] | None,
    connect: list[str] | None,
    listen: list[str] | None,
    run_dir: Path | None = None,
    identity: str | None = None,
) -> ExoConfig:
    """The command's config; ``--connect``/``--listen`` replace its Zenoh endpoints. With
    the ``run_dir`` of an access-controlled run, the session presents ``identity``, as a
    client of the endpoint it connects to (the monitor authenticates it and forwards it
    the stack's topics)."""
    cfg = load_config(config, overrides or [])
    chose_device = any(o.startswith("run.device=") for o in overrides or [])
    if run_dir is not None and config is None and not chose_device:
        # Joining a run: it is that run's device this command belongs to.
        run_configs = sorted(run_dir.glob("config-*.json"))
        if run_configs:
            cfg.run.device = load_config(run_configs[0]).run.device
    credentials = None if run_dir is None else run_dir / CREDENTIALS_FILE
    if credentials is not None and not credentials.exists():
        raise ConfigError(
            f"{run_dir} holds no {CREDENTIALS_FILE}: not the run dir of an "
            "exo up with access control"
        )
    if credentials is not None and (listen or not connect):
        raise ConfigError(
            "--run-dir joins as a client: give --connect (the monitor endpoint "
            "exo up prints) and no --listen"
        )
    if connect or listen:
        try:
            if credentials is not None:
                assert identity is not None
                endpoints = list(connect or [])
                cfg.zenoh = ZenohConfig(
                    mode="client",
                    connect=endpoints,
                    identity=identity,
                    password=read_password(credentials.parent, identity),
                    tls_root_ca=tls_root_ca(credentials.parent, endpoints[0]),
                )
            else:
                cfg.zenoh = ZenohConfig(
                    mode="peer", listen=list(listen or []), connect=list(connect or [])
                )
        except ValueError as exc:
            raise ConfigError(f"invalid Zenoh settings: {exc}") from exc
    return cfg


def record(
    out: Annotated[Path, typer.Option("--out", help="The MCAP file to write.")],
    config: ConfigOption = None,
    set_: SetOption = None,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    can: Annotated[bool, typer.Option("--can/--no-can", help="Record the CAN bus too.")] = True,
    decode_can: Annotated[
        bool,
        typer.Option(
            "--decode-can", help="Store DBC-decoded signals with every CAN frame (costs CPU)."
        ),
    ] = False,
    flush_period: Annotated[
        float, typer.Option(help="Seconds between chunk flushes (bounds what a crash loses).")
    ] = 0.05,
    duration: Annotated[
        float | None,
        typer.Option(help="Stop after this many seconds (default: until SIGTERM/Ctrl-C)."),
    ] = None,
    key_expr: Annotated[
        str | None,
        typer.Option("--keys", help="Zenoh key expression (default: --device's, or exo/**)."),
    ] = None,
    run_dir: RunDirOption = None,
    device: Annotated[
        str | None,
        typer.Option(
            help="Record this exoskeleton's keys only (exo/{device}/**); default: every "
            "device the session reaches. Its CAN bus is this device's (run.device)."
        ),
    ] = None,
) -> None:
    """Record every Zenoh topic and every CAN frame into a chunked, compressed MCAP."""
    from deploy.recording.recorder import RecorderOptions, run_recorder

    configure_logging("recorder")
    try:
        cfg = build_config(config, set_, connect, listen, run_dir, "recorder")
        if device is not None:
            cfg.run.device = keys.check_device(device)
        if key_expr is None:
            key_expr = keys.EVERYTHING if device is None else keys.for_device(device).all_data
        options = RecorderOptions(
            out=out,
            flush_period_s=flush_period,
            record_can=can,
            decode_can=decode_can,
            duration_s=duration,
            key_expr=key_expr,
        )
        from deploy.profiling import run_profiled

        code = run_profiled("recorder", lambda c: run_recorder(c, options), cfg)
    except (ExoError, ValueError) as exc:
        raise _fail(str(exc), 1) from exc
    raise typer.Exit(code)


def recover_command(
    source: Annotated[Path, typer.Argument(help="A recording cut off by a crash.")],
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", help="Where to write the repaired file (default: NAME.recovered.mcap)."
        ),
    ] = None,
) -> None:
    """Rebuild a complete, indexed MCAP from a truncated recording (after a crash/SIGKILL)."""
    from deploy.recording.recovery import recover

    target = out or source.with_suffix(".recovered.mcap")
    try:
        result = recover(source, target)
    except (OSError, ValueError) as exc:
        raise _fail(str(exc), 1) from exc
    info = result.as_dict()
    info.pop("topics")
    console.print_json(json.dumps(info))


def check_command(
    path: Annotated[Path, typer.Argument(help="An MCAP recording.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the full result as JSON.")] = False,
    device: DeviceFilterOption = None,
) -> None:
    """Validate a recording: structure, CRCs, summary, and per-topic sequence gaps."""
    from deploy.recording.validate import validate

    result = validate(path, _device_filter(device))
    if as_json:
        console.print_json(json.dumps(result))
    else:
        for line in _check_lines(result):
            console.print(line, soft_wrap=True)
    raise typer.Exit(0 if result["ok"] else 1)


def _check_lines(result: dict) -> list[str]:
    lines = [
        f"{result['path']}: {'OK' if result['ok'] else 'INVALID'} "
        f"({result['messages']} messages, {result['sequence_gaps']} sequence gaps, "
        f"{result['can_frames']} CAN frames)"
    ]
    lines += [f"  problem: {p}" for p in result["problems"]]
    if len(result.get("devices", {})) > 1:
        for name, entry in result["devices"].items():
            lines.append(
                f"  device {name}: {entry['messages']} msgs, {entry['sequence_gaps']} gaps"
            )
    for topic, entry in result["topics"].items():
        lines.append(
            f"  {topic}: {entry['messages']} msgs seq {entry['first_seq']}.."
            f"{entry['last_seq']} gaps {entry['gaps']}"
        )
    truth = result.get("truth")
    if truth is not None:
        for side, intervals in truth["standing_intervals_s"].items():
            shown = ", ".join(_interval(start, end) for start, end in intervals) or "none"
            lines.append(f"  true standing ({side} leg, simulation time): {shown}")
    return lines


def _interval(start: float, end: float | None) -> str:
    return f"{start:.2f}-{end:.2f} s" if end is not None else f"{start:.2f} s-end"


def replay_command(
    path: Annotated[Path, typer.Argument(help="An MCAP recording made by exo record.")],
    speed: Annotated[float, typer.Option(help="1.0 = real time, 2.0 twice as fast.")] = 1.0,
    fast: Annotated[bool, typer.Option("--fast", help="As fast as possible (no pacing).")] = False,
    topics: Annotated[
        list[str] | None,
        typer.Option("--topic", help="Only keys matching this Zenoh key expression (repeatable)."),
    ] = None,
    can: Annotated[
        bool, typer.Option("--can/--no-can", help="Put the recorded CAN frames on the bus too.")
    ] = True,
    config: ConfigOption = None,
    set_: SetOption = None,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    wait_for: Annotated[
        list[str] | None,
        typer.Option("--wait-for", help="Start only when this service's liveliness token exists."),
    ] = None,
    device: DeviceFilterOption = None,
    to_device: Annotated[
        str | None,
        typer.Option(
            "--to-device",
            help="Send the topics as this device's (a stack run with --device NAME); "
            "default: as recorded (a recording made before devices: as run.device's).",
        ),
    ] = None,
) -> None:
    """Republish a recording onto Zenoh (original keys, bit-identical payloads) and CAN."""
    from deploy.recording.replay import ReplayOptions, replay

    configure_logging("replay")
    try:
        cfg = build_config(config, set_, connect, listen)
        stats = replay(
            cfg,
            ReplayOptions(
                path=path,
                speed=speed,
                as_fast_as_possible=fast,
                key_exprs=list(topics or []),
                replay_can=can,
                wait_for=list(wait_for or []),
                device=_device_filter(device),
                to_device=None if to_device is None else keys.check_device(to_device),
            ),
        )
    except (ExoError, ValueError, OSError) as exc:
        raise _fail(str(exc), 1) from exc
    console.print_json(json.dumps(stats))


def trace_command(
    path: Annotated[Path, typer.Argument(help="An MCAP recording.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
    device: DeviceFilterOption = None,
) -> None:
    """Per-hop latency percentiles (IMU → phase → torque → CAN) from a recording."""
    from deploy.recording.trace import render_table, trace

    result = trace(path, _device_filter(device))
    if as_json:
        console.print_json(json.dumps(result))
    else:
        console.print(render_table(result))


def convert_command(
    path: Annotated[Path, typer.Argument(help="An MCAP recording.")],
    to: Annotated[str, typer.Option("--to", help="rrd (rerun) or csv (one file per topic).")],
    out: Annotated[
        Path | None, typer.Option("--out", help="Output file (rrd) or directory (csv).")
    ] = None,
    device: DeviceFilterOption = None,
) -> None:
    """Convert a recording: --to rrd for the rerun viewer, --to csv for spreadsheets/MATLAB."""
    from deploy.recording.convert import to_csv, to_rrd

    if to == "rrd":
        target = out or path.with_suffix(".rrd")
        info = to_rrd(path, target, _device_filter(device))
    elif to == "csv":
        target = out or path.with_suffix("")
        info = to_csv(path, target)
    else:
        raise _fail(f"unknown target {to!r}; choose rrd or csv")
    console.print_json(json.dumps(info))


def dashboard_command(
    connect: ConnectOption = None,
    listen: ListenOption = None,
    config: ConfigOption = None,
    set_: SetOption = None,
    save: Annotated[
        Path | None,
        typer.Option("--save", help="Write an .rrd instead of streaming to a viewer (headless)."),
    ] = None,
    viewer: Annotated[
        str, typer.Option(help="rerun viewer gRPC URL (start one with `rerun --bind 127.0.0.1`).")
    ] = "rerun+http://127.0.0.1:9876/proxy",
    duration: Annotated[
        float | None, typer.Option(help="Stop after this many seconds (default: Ctrl-C).")
    ] = None,
    can: Annotated[
        bool, typer.Option("--can/--no-can", help="Also read the CAN bus (frame rates, errors).")
    ] = True,
    run_dir: RunDirOption = None,
    device: Annotated[
        str | None,
        typer.Option(
            help="The exoskeleton to draw (default: the run dir's, else run.device); '*' "
            "draws every device reached, each in its own recording (NAME-DEVICE.rrd)."
        ),
    ] = None,
) -> None:
    """Live rerun dashboard of a running stack (default blueprint: docs/recording.md)."""
    from deploy.recording.dashboard import run_dashboard

    configure_logging("dashboard")
    try:
        cfg = build_config(config, set_, connect, listen, run_dir, "dashboard")
        every_device = device == keys.ANY_DEVICE
        if device is not None and not every_device:
            cfg.run.device = keys.check_device(device)
        run_dashboard(
            cfg,
            save=save,
            viewer_url=None if save else viewer,
            duration_s=duration,
            read_can=can and not every_device,
            every_device=every_device,
        )
    except (ExoError, ValueError) as exc:
        raise _fail(str(exc), 1) from exc


def register(app: typer.Typer) -> None:
    """Add the recording commands to the ``exo`` app."""
    logging.getLogger("mcap").setLevel(logging.WARNING)
    app.command("record")(record)
    app.command("recover")(recover_command)
    app.command("check")(check_command)
    app.command("replay")(replay_command)
    app.command("trace")(trace_command)
    app.command("convert")(convert_command)
    app.command("dashboard")(dashboard_command)
