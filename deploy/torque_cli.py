"""``exo torque``: enable, disable, reset a fault, or ask the state of a running torque
service, over its Zenoh queryable ``exo/{device}/torque/control``."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import typer
import zenoh
from rich.console import Console

from exolink import keys
from exolink.access import CREDENTIALS_FILE, OPERATOR, read_password, tls_root_ca
from exolink.config import ZenohConfig, load_config
from exolink.errors import ConfigError
from exolink.zenoh_session import open_session

torque_app = typer.Typer(no_args_is_help=True, help="Command a running torque service.")
console = Console()
err_console = Console(stderr=True, soft_wrap=True)


def _endpoint(connect: str | None, run_dir: Path | None) -> str:
    if connect:
        return connect
    if run_dir is None:
        raise ConfigError("give --connect tcp/127.0.0.1:PORT or --run-dir of a running exo up")
    config_path = run_dir / "config-torque.json"
    if not config_path.exists():
        raise ConfigError(f"{config_path} not found: is {run_dir} the run dir of an exo up?")
    listen = load_config(config_path).zenoh.listen
    if not listen:
        raise ConfigError(f"the torque service in {config_path} listens on no endpoint")
    return listen[0]


def _device(device: str | None, run_dir: Path | None, action: str) -> keys.DeviceKeys:
    """The device to command: --device, else the run dir's, else the default one.
    ``*`` (every device on the network) only asks; a command names its exoskeleton."""
    if device is None:
        config_path = None if run_dir is None else run_dir / "config-torque.json"
        if config_path is not None and config_path.exists():
            return keys.for_device(load_config(config_path).run.device)
        return keys.for_device(keys.DEFAULT_DEVICE)
    if device == keys.ANY_DEVICE:
        if action != "status":
            raise ConfigError(
                f"{action} commands one exoskeleton: give --device NAME, not '*' "
                "('*' is for status)"
            )
        return keys.DeviceKeys.any()
    try:
        return keys.for_device(device)
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc


def _devices_to_ask(session: zenoh.Session, target: keys.DeviceKeys) -> list[keys.DeviceKeys]:
    """``target``, or for every device those whose torque service is alive. One query
    per device: a torque service's access rules take a command on its own key only, so
    a query on ``exo/*/torque/control`` would be refused."""
    if target.device != keys.ANY_DEVICE:
        return [target]
    alive = {
        keys.split_device(str(reply.ok.key_expr))[0]
        for reply in session.liveliness().get(target.alive("torque"), timeout=1.0)
        if reply.ok is not None
    }
    return [keys.for_device(name) for name in sorted(d for d in alive if d is not None)]


def _timed_out(reply: zenoh.Reply) -> bool:
    return reply.err is not None and bytes(reply.err.payload) == b"Timeout"


def operator_session(endpoint: str, run_dir: Path | None) -> ZenohConfig:
    """A client of ``endpoint``; with the run dir of an ``exo up``, as the operator (the
    only identity whose commands the torque service takes when access control is on)."""
    ca = tls_root_ca(run_dir, endpoint)
    if run_dir is None or not (run_dir / CREDENTIALS_FILE).exists():
        return ZenohConfig(mode="client", connect=[endpoint], tls_root_ca=ca)
    return ZenohConfig(
        mode="client",
        connect=[endpoint],
        identity=OPERATOR,
        password=read_password(run_dir, OPERATOR),
        tls_root_ca=ca,
    )


def _query(
    action: str, side: str, connect: str | None, run_dir: Path | None, device: str | None
) -> None:
    try:
        target = _device(device, run_dir, action)
        endpoint = _endpoint(connect, run_dir)
        session = open_session(operator_session(endpoint, run_dir))
    except ConfigError as exc:
        err_console.print(f"[bold red]error:[/] {exc}")
        raise typer.Exit(2) from exc
    except zenoh.ZError as exc:
        hint = (
            ""
            if run_dir
            else (
                " (a stack with access control takes commands only "
                "from its operator: give --run-dir)"
            )
        )
        err_console.print(f"[bold red]error:[/] cannot reach {endpoint}: {exc}{hint}")
        raise typer.Exit(1) from exc
    try:
        # A fresh session learns the service's queryable a moment after it connects; a
        # query sent before then matches nothing and is retried (it was never delivered).
        # Through a router a query can also come back as a "Timeout" error from a hop on
        # the way (a loaded exo host): not an answer, so it is asked again.
        deadline = time.monotonic() + 5.0
        answered: dict[str, list[zenoh.Reply]] = {}
        while time.monotonic() < deadline:
            devices = _devices_to_ask(session, target)
            waiting = [d for d in devices if d.device not in answered]
            if devices and not waiting:
                break
            for device in waiting:
                got = [
                    reply
                    for reply in session.get(
                        f"{device.torque_control}?action={action}&side={side}", timeout=1.0
                    )
                    if not _timed_out(reply)
                ]
                if got:
                    answered[device.device] = got
            time.sleep(0.05)
        replies = [reply for got in answered.values() for reply in got]
    finally:
        session.close()
    if not replies:
        err_console.print(
            f"[bold red]error:[/] no torque service of device {target.device!r} answered "
            f"on {endpoint}"
        )
        raise typer.Exit(1)
    for reply in replies:
        if reply.ok is not None:
            answer = json.loads(bytes(reply.ok.payload))
            owner = keys.split_device(str(reply.ok.key_expr))[0]
            prefix = f"{owner} " if target.device == keys.ANY_DEVICE else ""
            for leg, state in answer["sides"].items():
                console.print(f"{prefix}{leg}: {state['state']} — {state['result']}")
        else:
            err_console.print(f"[bold red]refused:[/] {bytes(reply.err.payload).decode()}")
            raise typer.Exit(1)


ConnectOption = Annotated[
    str | None, typer.Option(help="Zenoh endpoint of the torque service, e.g. tcp/127.0.0.1:7447.")
]
RunDirOption = Annotated[
    Path | None,
    typer.Option(
        help="Run dir of an exo up: its config-torque.json gives the endpoint, its "
        "credentials the operator identity."
    ),
]
SideOption = Annotated[str, typer.Option(help="left, right or all.")]
DeviceOption = Annotated[
    str | None,
    typer.Option(
        help="The exoskeleton (run.device); default: the run dir's, else exo1. "
        "status takes '*' for every device on the network."
    ),
]


@torque_app.command()
def enable(
    side: SideOption = "all",
    connect: ConnectOption = None,
    run_dir: RunDirOption = None,
    device: DeviceOption = None,
) -> None:
    """Enter motor mode again after a disable (a FAULT needs `reset` first)."""
    _query("enable", side, connect, run_dir, device)


@torque_app.command()
def disable(
    side: SideOption = "all",
    connect: ConnectOption = None,
    run_dir: RunDirOption = None,
    device: DeviceOption = None,
) -> None:
    """Fade assistance out and leave motor mode."""
    _query("disable", side, connect, run_dir, device)


@torque_app.command()
def reset(
    side: SideOption = "all",
    connect: ConnectOption = None,
    run_dir: RunDirOption = None,
    device: DeviceOption = None,
) -> None:
    """Clear a latched FAULT (to DISABLED; then `enable`)."""
    _query("reset", side, connect, run_dir, device)


@torque_app.command()
def status(
    side: SideOption = "all",
    connect: ConnectOption = None,
    run_dir: RunDirOption = None,
    device: DeviceOption = None,
) -> None:
    """Each leg's safety state."""
    _query("status", side, connect, run_dir, device)
