"""deploy/bench/output: one way for every benchmark to hand over its result."""

import io
import json
import math

from rich.console import Console

from deploy.bench.output import emit, figures


def test_figures_name_each_scalar_by_its_path():
    result = [{"server": "exo-relay", "latency": {"p50_ms": 0.4, "p99_ms": 1.5}}, {"ratio": 2.0}]
    assert list(figures(result)) == [
        ("0.server", "exo-relay"),
        ("0.latency.p50_ms", 0.4),
        ("0.latency.p99_ms", 1.5),
        ("1.ratio", 2.0),
    ]
    # A list of plain numbers is one figure, not one row per number.
    assert list(figures({"delays_ticks": [1, 3]})) == [("delays_ticks", [1, 3])]


def test_emit_writes_the_whole_json_and_shows_the_figures(tmp_path):
    result = {"p50_us": 507.6, "missing": math.nan, "nested": {"sent": 1500}}
    out = tmp_path / "deep" / "bench.json"
    console = Console(file=io.StringIO(), width=100)
    emit(result, title="a bench", out=out, console=console)
    assert json.loads(out.read_text().replace("NaN", "null")) == {
        "p50_us": 507.6,
        "missing": None,
        "nested": {"sent": 1500},
    }
    shown = console.file.getvalue()
    assert "nested.sent" in shown and "1500" in shown and "507.6" in shown and "—" in shown


def test_emit_as_json_prints_the_json_alone(capsys):
    emit({"sent": 3}, title="a bench", as_json=True)
    assert json.loads(capsys.readouterr().out) == {"sent": 3}
