"""``exo up``: bring the stack up, run the scenario, bring it down, write the report."""

from __future__ import annotations

import json
import logging
import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np

from deploy.launch.report import build_report
from deploy.launch.stack import Stack, UpOptions
from exolink import keys
from exolink.can_bus import public_channel

log = logging.getLogger("exo.launcher")


def _read_stats(stats_dir: Path) -> dict[str, dict[str, Any]]:
    stats = {}
    for path in stats_dir.glob("*.json"):
        try:
            stats[path.stem] = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            log.error("cannot read %s: %s", path, exc)
    return stats


SIGNALS_FILE = "signals.npz"


def _save_signals(stack: Stack) -> Path:
    """The monitor's per-leg series (truth, phase, torque), for plots and evaluations:
    ``{side}/{name}`` arrays, e.g. ``right/torque_ref`` (deploy/evaluation/torque.py reads it)."""
    assert stack.monitor is not None
    arrays = {
        f"{side}/{name}": values
        for side in keys.LEG_SIDES
        for name, values in stack.monitor.arrays(side).items()
    }
    path = stack.run_dir / SIGNALS_FILE
    np.savez_compressed(path, **arrays)
    return path


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _already_stopping(signum: int, frame: object) -> None:
    log.warning("already stopping; signal %d ignored", signum)


def _shield_the_stop() -> None:
    """Once the stack is stopping, another SIGTERM must not cut the stop or the report short."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _already_stopping)


def up(options: UpOptions) -> tuple[dict[str, Any], int]:
    """Bring the stack up, run the scenario, bring it down; return (report, exit code)."""
    # SIGTERM (docker stop, a supervisor, kill) takes Ctrl-C's path: every service is
    # stopped, the report written, and the host's RT limit put back.
    if threading.current_thread() is not threading.main_thread():
        return _up(options)
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        return _up(options)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _up(options: UpOptions) -> tuple[dict[str, Any], int]:
    with Stack(options) as stack:
        print(f"run directory: {stack.run_dir}")
        print(
            f"CAN bus: interface={stack.can_interface} channel={public_channel(stack.can_channel)}"
        )
        print(f"zenoh monitor endpoint: {stack.monitor_zenoh.listen[0]}", flush=True)
        try:
            stack.start()
            stack.run_scenario()
        except KeyboardInterrupt:
            stack.aborted = "interrupted"
        _shield_the_stop()
        codes = stack.stop()
        stats = _read_stats(stack.run_dir / "stats")
        assert stack.monitor is not None
        report = build_report(stack, codes, stats)
        report.setdefault("paths", {})["signals"] = str(_save_signals(stack))
    report_path = options.report or stack.run_dir / "report.json"
    report_path.parent.mkdir(parents=True, exist_ok=True)
    report_path.write_text(json.dumps(report, indent=2))
    report.setdefault("paths", {})["report"] = str(report_path)
    clean = stack.aborted is None and all(
        code == 0 or stack.processes[name].killed_by_scenario for name, code in codes.items()
    )
    return report, 0 if clean else 1
