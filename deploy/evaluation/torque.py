"""``exo eval torque``: the paper's Fig. 9B, measured in the distributed loop.

For each walking speed it brings the whole stack up (real processes, real buses, the
chosen phase estimator), walks the ``walk-{speed}`` scenario and takes Eq. 14 from the
run's own report. Then it measures the closed-loop torque bandwidth at 16 N·m and the
unpowered backdrive torque (deploy/bench/torque_bandwidth.py, offline/motor_emul/characterise.py),
and writes one JSON table and one figure: tracking error per speed next to the paper's,
and reference against measured torque over a few strides at each speed.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deploy.launch.stack import UpOptions
from deploy.launch.up import SIGNALS_FILE, up
from exolink.can_loopback import INTERFACE_NAME as LOOPBACK_INTERFACE
from exolink.config import load_config
from exolink.errors import ConfigError

log = logging.getLogger("exo.eval.torque")

# Fig. 9B of the paper: tracking RMS error in % of peak at 0.5 / 1.0 / 1.5 / 2.0 m/s.
PAPER_TRACKING_PCT = {0.5: 4.6, 1.0: 3.0, 1.5: 3.7, 2.0: 3.9}
TARGET_PCT = 3.0


@dataclass(frozen=True)
class SpeedResult:
    speed_mps: float
    report: dict[str, Any]
    signals: dict[str, np.ndarray]

    @property
    def tracking_pct(self) -> float | None:
        return self.report["torque"]["rms_error_pct_of_peak"]

    @property
    def faults(self) -> list[str]:
        """Why a leg latched FAULT during the run: its tracking then covers only the
        time before, and the run does not meet anything."""
        return [
            f"{event['side']}: {event['reason']}"
            for event in self.report["torque"].get("safety_events", [])
            if event.get("to_state") == "FAULT"
        ]

    def row(self) -> dict[str, Any]:
        torque, latency = self.report["torque"], self.report["latency_ms"]
        return {
            "speed_mps": self.speed_mps,
            "rms_error_pct_of_peak": self.tracking_pct,
            "paper_pct": PAPER_TRACKING_PCT.get(self.speed_mps),
            "meets_3pct": (
                self.tracking_pct is not None
                and self.tracking_pct <= TARGET_PCT
                and not self.faults
            ),
            "faults": self.faults,
            "peak_desired_nm": torque["peak_desired_nm"],
            "max_abs_command_nm": torque["max_abs_command_nm"],
            "per_side": torque.get("per_side", {}),
            "phase_pearson_r": self.report["phase"]["pearson_r"],
            "imu_to_can_p50_ms": latency["imu_to_can_p50"],
            "imu_to_can_p99_ms": latency["imu_to_can_p99"],
            "imu_overruns": self.report.get("timing", {}).get("imu_overruns"),
            "torque_loop": self.report.get("timing", {}).get("torque_loop"),
            "rt_throttling": self.report.get("timing", {}).get("rt_throttling"),
            "all_services_exit_0": all(
                s["exit_code"] == 0 for s in self.report["services"].values()
            ),
            "report": self.report["paths"]["report"],
        }


def _load_signals(run_dir: Path) -> dict[str, np.ndarray]:
    path = run_dir / SIGNALS_FILE
    if not path.exists():
        return {}
    with np.load(path) as data:
        return {name: data[name] for name in data.files}


def run_speed(
    speed: float,
    out_dir: Path,
    *,
    estimator: str,
    duration_s: float,
    overrides: Sequence[str],
    rt_throttling: str = "keep",
) -> SpeedResult:
    name = f"walk-{speed:.1f}"
    run_dir = out_dir / name
    # A bus of the run's own, so that another stack on this machine never shares it:
    # a fresh exo-loopback channel, or any free port for a bus server (`remote`).
    interface = load_config(overrides=list(overrides)).can.interface
    channel = (
        f"eval-{os.getpid()}-{speed:.1f}"
        if interface == LOOPBACK_INTERFACE
        else "ws://127.0.0.1:0/"
    )
    options = UpOptions(
        scenario=name,
        duration_s=duration_s,
        report=out_dir / f"{name}.json",
        run_dir=run_dir,
        overrides=[f"phase.estimator={estimator}", f"can.channel={channel}", *overrides],
        rt_throttling=rt_throttling,
    )
    report, _ = up(options)
    return SpeedResult(speed, report, _load_signals(run_dir))


def evaluate(
    out_dir: Path,
    *,
    speeds: Sequence[float] = (0.5, 1.0, 1.5, 2.0),
    estimator: str = "lstm",
    duration_s: float = 20.0,
    overrides: Sequence[str] = (),
    bench: bool = True,
    progress: Callable[[str], None] = log.info,
    rt_throttling: str = "keep",
) -> dict[str, Any]:
    unknown = [s for s in speeds if s not in PAPER_TRACKING_PCT]
    if unknown:
        raise ConfigError(f"speeds must be among {sorted(PAPER_TRACKING_PCT)}, got {unknown}")
    load_config(overrides=list(overrides))  # fail on a bad override before any bring-up
    out_dir.mkdir(parents=True, exist_ok=True)
    results = []
    for speed in speeds:
        progress(f"walk-{speed:.1f}: {duration_s:g} s with the {estimator} estimator …")
        result = run_speed(
            speed,
            out_dir,
            estimator=estimator,
            duration_s=duration_s,
            overrides=overrides,
            rt_throttling=rt_throttling,
        )
        progress(f"walk-{speed:.1f}: tracking {result.tracking_pct} % of peak")
        results.append(result)
    table: dict[str, Any] = {
        "estimator": estimator,
        "duration_s": duration_s,
        "overrides": list(overrides),
        "rt_throttling": rt_throttling,
        "target_pct": TARGET_PCT,
        "speeds": [r.row() for r in results],
    }
    if bench:
        progress("closed-loop bandwidth at 16 N m and backdrive …")
        table["bandwidth"] = _bench(overrides)
    figure = out_dir / "torque_tracking.png"
    plot(results, figure, table.get("bandwidth"))
    table["figure"] = str(figure)
    (out_dir / "torque_eval.json").write_text(json.dumps(table, indent=2))
    return table


def _bench(overrides: Sequence[str]) -> dict[str, Any]:
    from deploy.bench.torque_bandwidth import closed_loop_bandwidth, slew_limited_bandwidth_hz
    from offline.motor_emul.characterise import backdrive_rms
    from services.motor_emul.actuator import ActuatorParams, actuator_from_config

    config = load_config(overrides=list(overrides))
    closed = closed_loop_bandwidth(config)
    wearing = closed_loop_bandwidth(config, max_rate_nm_per_s=config.torque.max_rate_nm_per_s)
    actuator: ActuatorParams = actuator_from_config(config.motor_emul)
    backdrive = backdrive_rms(actuator)
    return {
        "actuator_profile": config.motor_emul.actuator_profile,
        **{k: v for k, v in closed.to_dict().items() if k != "gain_curve"},
        "with_wearing_rate_limit_hz": wearing.result.bandwidth_hz,
        "slew_limit_hz": slew_limited_bandwidth_hz(16.0, config.torque.max_rate_nm_per_s),
        "gain_curve": closed.to_dict()["gain_curve"],
        "backdrive_rms_nm_at_1mps": backdrive.rms_nm,
        "backdrive_peak_nm_at_1mps": backdrive.peak_nm,
    }


def plot(
    results: Sequence[SpeedResult], path: Path, bandwidth: dict[str, Any] | None = None
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    fig = plt.figure(figsize=(13, 3.2 * (n + 1) / 2 + 1))
    grid = fig.add_gridspec(2 + (n + 1) // 2, 2)
    bars = fig.add_subplot(grid[0:2, 0])
    x = np.arange(n)
    ours = [r.tracking_pct if r.tracking_pct is not None else np.nan for r in results]
    paper = [PAPER_TRACKING_PCT[r.speed_mps] for r in results]
    bars.bar(x - 0.2, paper, 0.4, label="paper (Fig. 9B)", color="#bbbbbb")
    bars.bar(x + 0.2, ours, 0.4, label="this stack", color="#1f77b4")
    bars.axhline(TARGET_PCT, color="k", ls="--", lw=0.8, label=f"target {TARGET_PCT} %")
    bars.set_xticks(x, [f"{r.speed_mps:.1f} m/s" for r in results])
    bars.set_ylabel("RMS error [% of peak]  (Eq. 14)")
    bars.set_title("Assistive torque tracking")
    bars.legend(fontsize=8)
    if bandwidth and "gain_curve" in bandwidth:
        gain = fig.add_subplot(grid[0:2, 1])
        curve = bandwidth["gain_curve"]
        gain.semilogx(curve["frequency_hz"], 20 * np.log10(np.maximum(curve["gain"], 1e-6)))
        gain.axhline(-3, color="k", ls="--", lw=0.8)
        gain.axvline(bandwidth["bandwidth_hz"], color="r", lw=0.8)
        gain.set_title(
            f"Closed-loop torque, 16 N m, output locked: "
            f"−3 dB at {bandwidth['bandwidth_hz']:.1f} Hz"
        )
        gain.set_xlabel("frequency [Hz]")
        gain.set_ylabel("|τ_a / τ_ref| [dB]")
        gain.grid(True, which="both", alpha=0.3)
    for i, result in enumerate(results):
        ax = fig.add_subplot(grid[2 + i // 2, i % 2])
        sig = result.signals
        side = next((s for s in ("right", "left") if f"{s}/torque_ref" in sig), None)
        if side is None:
            ax.text(0.5, 0.5, "no signals recorded", ha="center", transform=ax.transAxes)
        else:
            ref = sig[f"{side}/torque_ref"]
            measured = sig[f"{side}/torque_measured"]
            start = max(0, ref.size // 2 - 1500)
            t = np.arange(ref.size)[start : start + 3000] / 1000.0
            ax.plot(t, ref[start : start + 3000], label="τ_d (reference)", lw=1.2)
            ax.plot(t, measured[start : start + 3000], label="τ_a (torque sensor)", lw=0.9)
            ax.set_xlabel("control tick / 1000 [s]")
        ax.set_ylabel("torque [N m]")
        ax.set_title(f"{result.speed_mps:.1f} m/s: {ours[i]:.2f} % of peak")
        ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
