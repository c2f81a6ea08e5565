"""``exo fleet up``: N exo hosts and a station as network namespaces (deploy/fleet/up.py)."""

from __future__ import annotations

import json
import signal
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

fleet_app = typer.Typer(no_args_is_help=True)
console = Console()
err_console = Console(stderr=True, soft_wrap=True)


def _interrupted(*_: object) -> None:
    raise KeyboardInterrupt


@fleet_app.command("up")
def up_command(
    report: Annotated[
        Path, typer.Option("--report", help="Directory for the fleet report, logs and MCAP.")
    ],
    exos: Annotated[int, typer.Option(help="How many exo hosts.")] = 2,
    duration: Annotated[float, typer.Option(help="Seconds of walking on every exo.")] = 30.0,
    scenario: Annotated[str, typer.Option(help="Every exo's scenario.")] = "walk-1.0",
    cut: Annotated[
        str | None,
        typer.Option(help="Cut one exo's cable mid-walk: DEVICE@AT_S:FOR_S, e.g. exo1@10:2."),
    ] = None,
    restart_router_at: Annotated[
        float | None,
        typer.Option(help="Kill the station's router this many seconds into the walk, restart it."),
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="Override a config value on every exo (repeatable)."),
    ] = None,
    tls: Annotated[
        bool,
        typer.Option(
            "--tls/--no-tls", help="TLS between the hosts, with a certificate made for the run."
        ),
    ] = True,
) -> None:
    """A clinic on this machine: exo hosts and a station, a Zenoh router between them."""
    from deploy.fleet.network import FleetNetworkError, netns_unavailable_reason
    from deploy.fleet.up import FleetError, FleetOptions, LinkCut, fleet_up
    from exolink.node import configure_logging

    configure_logging("fleet")
    reason = netns_unavailable_reason()
    if reason is not None:
        err_console.print(f"[bold red]error:[/] cannot make the fleet's hosts: {reason}")
        raise typer.Exit(2)
    try:
        options = FleetOptions(
            report_dir=report,
            exos=exos,
            duration_s=duration,
            scenario=scenario,
            cut=None if cut is None else LinkCut.parse(cut),
            restart_router_at_s=restart_router_at,
            overrides=list(set_ or []),
            tls=tls,
        )
    except ValueError as exc:
        err_console.print(f"[bold red]error:[/] {exc}")
        raise typer.Exit(2) from exc
    # SIGTERM tears down as Ctrl-C does: every process stopped, every namespace removed.
    signal.signal(signal.SIGTERM, _interrupted)
    try:
        result = fleet_up(options)
    except (FleetError, FleetNetworkError) as exc:
        err_console.print(f"[bold red]error:[/] {exc}")
        raise typer.Exit(1) from exc
    except KeyboardInterrupt as exc:
        err_console.print("interrupted: every process stopped, every namespace removed")
        raise typer.Exit(130) from exc
    console.print(summary_table(result))
    console.print(f"report: {report / 'fleet.json'}  station recording: {report / 'station.mcap'}")
    failed = [d for d, s in result["devices"].items() if any(s.get("exit_codes", {"": 1}).values())]
    raise typer.Exit(1 if failed or not result["station"].get("check", {}).get("ok") else 0)


def summary_table(result: dict) -> Table:
    table = Table(title=f"fleet of {result['exos']} — {result['note']}")
    for column in (
        "device",
        "tracking %",
        "worst lateness ms",
        "cpu cores",
        "gaps at station",
        "exo→station p50/p99 ms",
    ):
        table.add_column(column)
    links = result["station"].get("links", {})
    gaps = result["station"].get("check", {}).get("sequence_gaps_by_device", {})
    for device, summary in result["devices"].items():
        latency = links.get(device, {}).get("exo_to_station_latency_ms", {})
        table.add_row(
            device,
            json.dumps(summary.get("tracking_pct_of_peak")),
            str(summary.get("torque_loop_worst_lateness_ms")),
            str(summary.get("stack_cpu_cores")),
            str(gaps.get(device)),
            f"{latency.get('p50')}/{latency.get('p99')}",
        )
    return table
