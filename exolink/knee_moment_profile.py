"""Normalised biological knee moment M_bio(φ) and the reference torque of Eq. 13.

``τ_r = A · M_bio(φ)``: the assistance follows the shape of the knee moment a
healthy walker produces, scaled by the assistance gain A [N·m].

Sign: positive = **extension** moment (the internal knee moment that opposes
flexion). With the project's θ_k (positive = flexed), a positive τ_r pushes the
knee toward smaller θ_k; the torque node maps this to the actuator's sign.

Shape: a periodic sum of Gaussian bumps hand-fit to the qualitative features of the
normative adult knee moment (Winter 1987/1991) and children's data (Chester et al.
2006), which share the same pattern. It is not a digitisation of either; see
docs/torque-profile.md for the bumps, their rationale and the plot.

For the 1 kHz loop the profile is a 1000-interval lookup table on [0, 100] with
linear interpolation; its peak magnitude is exactly 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from exolink.errors import ConfigError, SafetyError


class InvalidPhaseError(SafetyError, ValueError):
    """A phase that cannot index the profile (NaN, inf, or outside [0, 100]).

    Raised rather than returning 0 N·m, so that a broken estimator is noticed and
    handled by the caller (who should fade assistance out) instead of silently
    producing a plausible-looking torque.
    """


@dataclass(frozen=True)
class GaussianBump:
    """One feature of the moment curve: ``amplitude · exp(-½((φ - centre)/width)²)``."""

    name: str
    centre_pct: float
    amplitude: float
    width_pct: float

    def __post_init__(self) -> None:
        if not (0.0 <= self.centre_pct < 100.0 and 0.0 < self.width_pct <= 25.0):
            raise ConfigError(f"bad bump {self!r}")


# Relative amplitudes before normalisation (extension > 0). See docs/torque-profile.md.
KNEE_MOMENT_BUMPS: tuple[GaussianBump, ...] = (
    GaussianBump("loading-response extension", centre_pct=12.0, amplitude=1.0, width_pct=5.0),
    GaussianBump("mid/terminal-stance flexion", centre_pct=38.0, amplitude=-0.40, width_pct=6.5),
    GaussianBump("pre-swing extension", centre_pct=56.0, amplitude=0.22, width_pct=3.5),
    GaussianBump("terminal-swing flexion", centre_pct=91.0, amplitude=-0.40, width_pct=4.5),
)

TABLE_INTERVALS = 1000
_STEP_PCT = 100.0 / TABLE_INTERVALS


def bump_sum(phase_pct: ArrayLike, bumps: tuple[GaussianBump, ...] = KNEE_MOMENT_BUMPS) -> NDArray:
    """The un-normalised periodic bump sum (each bump is wrapped over ±1 cycle)."""
    phase = np.asarray(phase_pct, dtype=float)
    total = np.zeros_like(phase)
    for bump in bumps:
        for shift in (-100.0, 0.0, 100.0):
            z = (phase - bump.centre_pct - shift) / bump.width_pct
            total += bump.amplitude * np.exp(-0.5 * z * z)
    return total


def _build_table() -> NDArray:
    table = bump_sum(np.linspace(0.0, 100.0, TABLE_INTERVALS + 1))
    table[-1] = table[0]  # exactly periodic: M(100) = M(0)
    return table / np.max(np.abs(table))


_TABLE: NDArray = _build_table()
_TABLE.setflags(write=False)
_TABLE_LIST: list[float] = _TABLE.tolist()  # Python floats: fastest scalar indexing


def _check_scalar(phase_pct: float) -> float:
    phase = float(phase_pct)
    if not (0.0 <= phase <= 100.0):  # also rejects NaN
        raise InvalidPhaseError(f"phase must be a finite value in [0, 100], got {phase_pct!r}")
    return phase


@overload
def normalised_knee_moment(phase_pct: float) -> float: ...
@overload
def normalised_knee_moment(phase_pct: NDArray) -> NDArray: ...


def normalised_knee_moment(phase_pct: float | NDArray) -> float | NDArray:
    """M_bio(φ) in [-1, 1] for φ in [0, 100] (100 ≡ 0). Scalars in, float out.

    Raises :class:`InvalidPhaseError` if any phase is NaN, infinite or out of range.
    """
    if isinstance(phase_pct, np.ndarray) and phase_pct.ndim > 0:
        phase = phase_pct.astype(float, copy=False)
        if not np.all((phase >= 0.0) & (phase <= 100.0)):
            raise InvalidPhaseError("phase array holds NaN, inf or values outside [0, 100]")
        return np.interp(phase, np.linspace(0.0, 100.0, TABLE_INTERVALS + 1), _TABLE)
    phase = _check_scalar(phase_pct)
    position = phase / _STEP_PCT
    index = min(int(position), TABLE_INTERVALS - 1)
    fraction = position - index
    lo = _TABLE_LIST[index]
    return lo + fraction * (_TABLE_LIST[index + 1] - lo)


def reference_torque(phase_pct: float, assist_gain_nm: float) -> float:
    """Eq. 13: τ_r = A · M_bio(φ) [N·m], positive = extension.

    Raises :class:`InvalidPhaseError` for an unusable phase and :class:`ConfigError`
    for a gain that is negative (would invert the assistance) or non-finite.
    """
    if not (math.isfinite(assist_gain_nm) and assist_gain_nm >= 0.0):
        raise ConfigError(f"assist_gain_nm must be finite and >= 0, got {assist_gain_nm!r}")
    return assist_gain_nm * normalised_knee_moment(float(phase_pct))


def plot_profile(path: str | Path) -> Path:
    """Draw M_bio(φ) with its bumps and gait events to a PNG at ``path``; return the path."""
    # Local imports: the control loop imports this module and must not pay for matplotlib.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    phase = np.linspace(0.0, 100.0, 2001)
    scale = float(np.max(np.abs(bump_sum(np.linspace(0.0, 100.0, TABLE_INTERVALS + 1)))))

    fig = Figure(figsize=(8.0, 4.2), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.axvspan(60.0, 100.0, color="0.93", zorder=0)
    ax.text(80.0, 1.02, "swing (~60–100 %)", ha="center", va="bottom", fontsize=8)
    ax.text(30.0, 1.02, "stance (0–~60 %)", ha="center", va="bottom", fontsize=8)
    for bump in KNEE_MOMENT_BUMPS:
        ax.plot(phase, bump_sum(phase, (bump,)) / scale, lw=0.8, ls="--", label=bump.name)
    ax.plot(phase, normalised_knee_moment(phase), color="k", lw=2.0, label="M_bio(φ)")
    ax.set_xlim(0.0, 100.0)
    ax.set_ylim(-0.75, 1.12)
    ax.set_xlabel("gait phase φ [%] (0 = heel strike)")
    ax.set_ylabel("normalised knee moment (+ = extension)")
    ax.set_title("Normalised biological knee moment used for τ_r = A·M_bio(φ) (Eq. 13)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper right", bbox_to_anchor=(1.0, 0.93))
    fig.tight_layout()
    fig.savefig(out)
    return out
