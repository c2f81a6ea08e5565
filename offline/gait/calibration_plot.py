"""Synthetic vs real gait over the gait cycle: mean curves, Pearson r, and a figure.

Curves are per-stride means in 100 one-percent phase bins (samples with a defined phase;
a stride contributes one value per bin), then averaged over the strides of both legs:

- real (gait-real format): thigh pitch, shank pitch and knee flexion columns, strides from
  ``stride_lt/rt`` and phase from ``phase_lt/rt``, shown as mean ± SD across strides;
- synthetic: ground-truth angles of ``generate()`` for the calibration walker
  (``pattern="normal"`` at the reference height and speed of gait_model) and for the
  ``cp-crouch`` scenario's walker (``pattern="crouch"``), which must look different.

Each panel title gives the Pearson r between the normal model's mean curve and the first
real file's (healthy_young by default); the legend gives it for every curve. Stance is
shaded up to the real data's mean toe-off (falling contact edge, ≈ 60 % of the stride).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from exolink.errors import ConfigError
from exolink.scenario import load_scenario
from gaitsim.gait_model import REFERENCE_HEIGHT_M, REFERENCE_SPEED_MPS
from gaitsim.imu_synthesis import ImuErrorModel
from gaitsim.synthetic_source import GaitParams, generate, scenario_gait

JOINTS = ("thigh", "shank", "knee")
LABELS = {"thigh": "thigh pitch", "shank": "shank pitch", "knee": "knee flexion"}
REAL_COLUMNS = {
    "thigh": "thigh_pitch_{}_deg",
    "shank": "shank_pitch_{}_deg",
    "knee": "knee_flexion_{}_deg",
}
SYNTH_KEYS = {
    "thigh": "{}_thigh_angle_rad",
    "shank": "{}_shank_angle_rad",
    "knee": "{}_knee_angle_rad",
}
BINS = 100


def shared_dir() -> Path:
    """$EXO_SHARED_DIR, else the repository's sibling ``shared`` folder."""
    env = os.environ.get("EXO_SHARED_DIR")
    return Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared"


def gait_real_dir() -> Path:
    return shared_dir() / "data" / "gait-real"


@dataclass(frozen=True)
class CycleCurves:
    """Mean and SD (degrees) per 1 % phase bin of each joint, over ``strides`` strides."""

    name: str
    mean: dict[str, np.ndarray]
    sd: dict[str, np.ndarray]
    strides: int
    toe_off_pct: float | None = None


def stride_bin_means(phase: np.ndarray, stride: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(strides, 100) per-stride bin means; strides missing a bin are dropped."""
    ok = ~np.isnan(phase)
    ids, inverse = np.unique(stride[ok], return_inverse=True)
    bins = np.clip(np.floor(phase[ok]).astype(int), 0, BINS - 1)
    flat = inverse * BINS + bins
    sums = np.bincount(flat, values[ok], len(ids) * BINS).reshape(len(ids), BINS)
    counts = np.bincount(flat, None, len(ids) * BINS).reshape(len(ids), BINS)
    full = np.all(counts > 0, axis=1)
    return sums[full] / counts[full]


def _curves(
    name: str, per_joint: dict[str, list[np.ndarray]], toe_off: float | None = None
) -> CycleCurves:
    stacks = {j: np.concatenate(per_joint[j], axis=0) for j in JOINTS}
    n = len(stacks["thigh"])
    if n < 2:
        raise ConfigError(f"{name}: fewer than two complete strides to average")
    return CycleCurves(
        name,
        {j: s.mean(axis=0) for j, s in stacks.items()},
        {j: s.std(axis=0, ddof=1) for j, s in stacks.items()},
        n,
        toe_off,
    )


def real_cycle_curves(path: str | Path) -> CycleCurves:
    """Curves of one gait-real CSV (README columns)."""
    path = Path(path)
    try:
        data = np.genfromtxt(path, delimiter=",", names=True)
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc}") from exc
    per_joint: dict[str, list[np.ndarray]] = {j: [] for j in JOINTS}
    toe_offs = []
    try:
        for side in ("lt", "rt"):
            phase, stride = data[f"phase_{side}"], data[f"stride_{side}"]
            for j in JOINTS:
                per_joint[j].append(
                    stride_bin_means(phase, stride, data[REAL_COLUMNS[j].format(side)])
                )
            contact = data[f"contact_{side}"] >= 500
            falling = np.flatnonzero(contact[:-1] & ~contact[1:]) + 1
            toe_offs.extend(p for p in phase[falling] if not math.isnan(p))
    except ValueError as exc:  # a missing field in the structured array
        raise ConfigError(f"{path} is not in the gait-real format: {exc}") from exc
    return _curves(path.stem, per_joint, float(np.mean(toe_offs)) if toe_offs else None)


def synthetic_cycle_curves(
    name: str, params: GaitParams, duration_s: float = 60.0, rate_hz: float = 200.0, seed: int = 0
) -> CycleCurves:
    """Curves of the ground-truth angles of a synthetic walk."""
    d = generate(params, duration_s, rate_hz, seed, imu_errors=ImuErrorModel.ideal())
    per_joint: dict[str, list[np.ndarray]] = {j: [] for j in JOINTS}
    for side in ("left", "right"):
        phase = d[f"{side}_phase_pct"]
        stride = d[f"{side}_stride_index"]
        for j in JOINTS:
            per_joint[j].append(
                stride_bin_means(phase, stride, np.degrees(d[SYNTH_KEYS[j].format(side)]))
            )
    return _curves(name, per_joint)


def pearson_r(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a, b)[0, 1])


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    """RMS difference of two curves: what r ignores (offsets and scale)."""
    return float(np.sqrt(np.mean((a - b) ** 2)))


@dataclass(frozen=True)
class Comparison:
    real: list[CycleCurves]
    normal: CycleCurves
    crouch: CycleCurves

    def r(self, model: CycleCurves, joint: str, real_index: int = 0) -> float:
        return pearson_r(model.mean[joint], self.real[real_index].mean[joint])

    def table(self) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
        """{model: {real file: {joint: {"r", "rmse_deg"}}}} for both models, every file."""
        return {
            m.name: {
                real.name: {
                    j: {"r": self.r(m, j, i), "rmse_deg": rmse(m.mean[j], real.mean[j])}
                    for j in JOINTS
                }
                for i, real in enumerate(self.real)
            }
            for m in (self.normal, self.crouch)
        }


def compare(
    real_paths: list[Path] | None = None, *, duration_s: float = 60.0, seed: int = 0
) -> Comparison:
    """Real curves (default: healthy_young) vs the normal and crouch models."""
    paths = real_paths or [gait_real_dir() / "healthy_young.csv"]
    real = [real_cycle_curves(p) for p in paths]
    normal = GaitParams(speed_mps=round(REFERENCE_SPEED_MPS, 3), height_m=REFERENCE_HEIGHT_M)
    crouch, _ = scenario_gait(load_scenario("cp-crouch"))
    return Comparison(
        real,
        synthetic_cycle_curves("model normal", normal, duration_s, seed=seed),
        synthetic_cycle_curves("model crouch (cp-crouch)", crouch, duration_s, seed=seed),
    )


REAL_COLOURS = ("#1f77b4", "#2ca02c", "#9467bd")


def plot_comparison(cmp: Comparison, out: str | Path) -> Path:
    """Write the three-panel figure as PNG (Agg canvas; no pyplot, no display needed)."""
    from matplotlib.figure import Figure

    x = np.arange(BINS) + 0.5
    fig = Figure(figsize=(15, 5.6 + 0.25 * len(cmp.real)), layout="constrained")
    axes = fig.subplots(1, 3)
    toe_off = cmp.real[0].toe_off_pct
    for ax, joint in zip(axes, JOINTS, strict=True):
        if toe_off is not None:
            ax.axvspan(0, toe_off, color="0.93", zorder=0)
            ax.axvline(toe_off, color="0.6", lw=0.8, ls=":")
            ax.text(
                toe_off / 2,
                0.03,
                f"stance ≈ {toe_off:.0f} %",
                transform=ax.get_xaxis_transform(),
                ha="center",
                fontsize=8,
                color="0.35",
            )
        for i, real in enumerate(cmp.real):
            colour = REAL_COLOURS[i % len(REAL_COLOURS)]
            m, s = real.mean[joint], real.sd[joint]
            ax.fill_between(x, m - s, m + s, color=colour, alpha=0.18, lw=0)
            label = f"real {real.name} (mean ± SD, {real.strides} strides)"
            if i > 0:
                label += f": normal model r = {pearson_r(cmp.normal.mean[joint], m):.3f}"
            ax.plot(x, m, color=colour, lw=3.0 if i == 0 else 1.6, alpha=0.8, label=label)
        first = cmp.real[0].mean[joint]
        for model, style in (
            (cmp.normal, {"color": "k", "lw": 1.3}),
            (cmp.crouch, {"color": "#d62728", "lw": 1.8, "ls": "--"}),
        ):
            ax.plot(
                x,
                model.mean[joint],
                **style,
                label=f"{model.name}: r = {cmp.r(model, joint):.4f}, "
                f"RMSE {rmse(model.mean[joint], first):.1f}° vs {cmp.real[0].name}",
            )
        ax.set_title(
            f"{LABELS[joint]}: r = {cmp.r(cmp.normal, joint):.4f} "
            f"(normal model vs {cmp.real[0].name})",
            fontsize=10,
        )
        ax.set_xlabel("gait cycle [%] (0 = heel strike)")
        ax.set_ylabel(f"{LABELS[joint]} [deg]")
        ax.set_xlim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), frameon=False)
    fig.suptitle(
        "Synthetic gait model vs real gait (NONAN GaitPrint via nonanR); "
        "r: Pearson correlation of mean curves",
        fontsize=11,
    )
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, metadata={"Software": None})
    return path
