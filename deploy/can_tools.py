"""``exo can``: bus tools. ``exo can monitor`` is a live, DBC-decoded view of the CAN bus.

The DBC (``exolink.dbc.load_dbc``) is the single description of the frames: names and
signals come from cantools. MIT special frames share the command ids and would decode as
a command with every field at its maximum, so they are named (ENTER/EXIT/SET_ZERO) instead.
A pure :class:`BusMonitor` collects the statistics; the command only reads the bus and
renders them (a rich Live table on a terminal, plain text otherwise or with ``--text``).

Recording and replay use python-can's own tools against the same bus::

    python -m can.logger -i remote -c ws://127.0.0.1:PORT/ -f run.asc
    python -m can.player -i remote -c ws://127.0.0.1:PORT/ run.asc
"""

from __future__ import annotations

import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import cantools
import typer
from rich.console import Console
from rich.live import Live
from rich.table import Table

from exolink.can_codec import parse_special
from exolink.config import CanConfig, load_config
from exolink.dbc import load_dbc
from exolink.errors import ExoError

can_app = typer.Typer(no_args_is_help=True, help="CAN bus tools (monitor, DBC-decoded).")

RATE_WINDOW_S = 1.0


@can_app.callback()
def _can_group() -> None:
    """CAN bus tools (monitor, DBC-decoded)."""


@dataclass
class IdStats:
    arbitration_id: int
    name: str
    count: int = 0
    decode_errors: int = 0
    last_t_s: float = 0.0
    last_signals: dict[str, float | str] = field(default_factory=dict)
    recent: deque[float] = field(default_factory=deque)

    def rate_hz(self, now_s: float) -> float:
        while self.recent and self.recent[0] < now_s - RATE_WINDOW_S:
            self.recent.popleft()
        return len(self.recent) / RATE_WINDOW_S


class BusMonitor:
    """Per-arbitration-id statistics of observed frames; pure (time is passed in)."""

    def __init__(self, database: cantools.database.Database | None = None) -> None:
        self.database = database if database is not None else load_dbc()
        self.ids: dict[int, IdStats] = {}
        self.error_frames = 0
        self.remote_frames = 0
        self.extended_frames = 0
        self.unknown_frames = 0
        self.total = 0

    def _name(self, arbitration_id: int) -> str:
        try:
            return str(self.database.get_message_by_frame_id(arbitration_id).name)
        except KeyError:
            return "UNKNOWN"

    def observe(
        self,
        t_s: float,
        arbitration_id: int,
        data: bytes,
        *,
        is_extended_id: bool = False,
        is_remote_frame: bool = False,
        is_error_frame: bool = False,
    ) -> None:
        self.total += 1
        if is_error_frame:
            self.error_frames += 1
            return
        if is_remote_frame:
            self.remote_frames += 1
            return
        if is_extended_id:
            self.extended_frames += 1
            return
        stats = self.ids.get(arbitration_id)
        if stats is None:
            stats = self.ids[arbitration_id] = IdStats(arbitration_id, self._name(arbitration_id))
        stats.count += 1
        stats.last_t_s = t_s
        stats.recent.append(t_s)
        if stats.name == "UNKNOWN":
            self.unknown_frames += 1
            stats.last_signals = {"raw": bytes(data).hex(" ")}
            return
        special = parse_special(bytes(data)) if 0 < arbitration_id < 0x80 else None
        if special is not None:
            stats.last_signals = {"special": special.name}
            return
        try:
            decoded = self.database.decode_message(
                arbitration_id, bytes(data), decode_choices=False
            )
        except (cantools.database.DecodeError, ValueError, KeyError) as exc:
            stats.decode_errors += 1
            stats.last_signals = {"error": str(exc)}
            return
        stats.last_signals = {k: v for k, v in decoded.items() if k != "RESERVED"}

    def rows(self, now_s: float) -> list[tuple[str, str, int, float, str, int]]:
        """(id, name, count, rate Hz, signals, decode errors) per id, by id."""
        out = []
        for arbitration_id in sorted(self.ids):
            s = self.ids[arbitration_id]
            signals = " ".join(
                f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                for k, v in s.last_signals.items()
            )
            out.append(
                (
                    f"0x{arbitration_id:03X}",
                    s.name,
                    s.count,
                    s.rate_hz(now_s),
                    signals,
                    s.decode_errors,
                )
            )
        return out

    def counters(self) -> str:
        return (
            f"frames {self.total}  error frames {self.error_frames}  remote "
            f"{self.remote_frames}  extended {self.extended_frames}  unknown id "
            f"{self.unknown_frames}  decode errors "
            f"{sum(s.decode_errors for s in self.ids.values())}"
        )

    def table(self, now_s: float) -> Table:
        table = Table(title="CAN bus", caption=self.counters())
        for column in ("id", "message", "count", "rate Hz", "last signals", "errors"):
            table.add_column(column, justify="right" if column in ("count", "rate Hz") else "left")
        for ident, name, count, rate, signals, errors in self.rows(now_s):
            table.add_row(ident, name, str(count), f"{rate:.0f}", signals, str(errors))
        return table

    def text(self, now_s: float) -> str:
        lines = [
            f"{ident} {name:<18} count={count} rate={rate:.0f}Hz errors={errors} {signals}"
            for ident, name, count, rate, signals, errors in self.rows(now_s)
        ]
        return "\n".join([*lines, self.counters()])


def _bus_config(config: Path | None, interface: str | None, channel: str | None) -> CanConfig:
    can_config = load_config(config).can
    updates = {k: v for k, v in (("interface", interface), ("channel", channel)) if v}
    return CanConfig.model_validate({**can_config.model_dump(), **updates})


def run_monitor(
    can_config: CanConfig,
    duration_s: float | None,
    text: bool,
    once: bool,
    period_s: float = 1.0,
    console: Console | None = None,
) -> BusMonitor:
    """Read the bus until ``duration_s`` (None: until Ctrl-C) and render as asked."""
    from exolink.can_bus import BUS_IO_ERRORS, CanBusError, open_bus

    console = console or Console()
    monitor = BusMonitor()
    start = time.monotonic()
    deadline = None if duration_s is None else start + duration_s
    live = (
        None if (text or once) else Live(monitor.table(0.0), console=console, refresh_per_second=4)
    )
    next_print = start + period_s
    with open_bus(can_config) as bus:
        if live is not None:
            live.start()
        try:
            while deadline is None or time.monotonic() < deadline:
                try:
                    msg = bus.recv(timeout=0.05)
                except BUS_IO_ERRORS as exc:
                    raise CanBusError(f"CAN receive failed: {exc!r}") from exc
                now = time.monotonic()
                if msg is not None:
                    monitor.observe(
                        now - start,
                        msg.arbitration_id,
                        bytes(msg.data),
                        is_extended_id=msg.is_extended_id,
                        is_remote_frame=msg.is_remote_frame,
                        is_error_frame=msg.is_error_frame,
                    )
                if live is not None:
                    live.update(monitor.table(now - start))
                elif text and not once and now >= next_print:
                    print(monitor.text(now - start), "\n", flush=True)
                    next_print = now + period_s
        except KeyboardInterrupt:
            pass
        finally:
            if live is not None:
                live.stop()
    if live is None:
        print(monitor.text(time.monotonic() - start), flush=True)
    return monitor


@can_app.command("monitor")
def monitor_command(
    config: Annotated[Path | None, typer.Option("--config", help="YAML config file.")] = None,
    interface: Annotated[
        str | None,
        typer.Option(help="python-can interface (default: can.interface of the config)."),
    ] = None,
    channel: Annotated[
        str | None, typer.Option(help="python-can channel (default: can.channel of the config).")
    ] = None,
    duration: Annotated[
        float | None, typer.Option(help="Stop after this many seconds (default: until Ctrl-C).")
    ] = None,
    once: Annotated[
        bool,
        typer.Option(help="Collect for --duration (default 1 s), print one text snapshot, exit."),
    ] = False,
    text: Annotated[
        bool,
        typer.Option(
            help="Plain text snapshots instead of the live table (default when not a TTY)."
        ),
    ] = False,
) -> None:
    """Live decoded view of the bus: per id the DBC message, rate, last signals, errors."""
    try:
        can_config = _bus_config(config, interface, channel)
        if once and duration is None:
            duration = 1.0
        run_monitor(can_config, duration, text or not sys.stdout.isatty(), once)
    except ExoError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc


if __name__ == "__main__":
    can_app()
