"""How every benchmark hands over its result: the JSON, whole, to a file or stdout, and
a table of its figures for a person. One helper, so each script's output reads alike
and a change of format is made once."""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table


def figures(result: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """The result's scalar leaves, named by their path (``server.cpu_s``, ``0.p50_ms``)."""
    if isinstance(result, dict):
        for key, value in result.items():
            yield from figures(value, f"{prefix}{key}.")
    elif isinstance(result, list | tuple) and any(isinstance(v, dict | list) for v in result):
        for i, value in enumerate(result):
            yield from figures(value, f"{prefix}{i}.")
    else:
        yield prefix.rstrip("."), result


def _shown(value: Any) -> str:
    if isinstance(value, float):
        return "—" if math.isnan(value) else f"{value:.4g}"
    if isinstance(value, list | tuple):
        return ", ".join(_shown(v) for v in value)
    return "—" if value is None else str(value)


def figure_table(result: Any, title: str) -> Table:
    table = Table(title=title)
    table.add_column("figure")
    table.add_column("value", justify="right")
    for name, value in figures(result):
        table.add_row(name, _shown(value))
    return table


def write_json(result: Any, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")


def emit(
    result: Any,
    *,
    title: str,
    out: Path | None = None,
    as_json: bool = False,
    console: Console | None = None,
) -> None:
    """Write ``result`` as JSON to ``out`` (its folder made); print the JSON to stdout
    with ``as_json`` (for a pipe), the table of figures otherwise."""
    if out is not None:
        write_json(result, out)
    if as_json:
        sys.stdout.write(json.dumps(result, indent=2) + "\n")
        return
    console = console or Console()
    console.print(figure_table(result, title))
    if out is not None:
        console.print(f"written to {out}")


def add_output_options(parser: Any) -> None:
    """``--out FILE`` and ``--json``, the same on every benchmark's command line."""
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    parser.add_argument(
        "--json", action="store_true", help="print the JSON instead of the table of figures"
    )
