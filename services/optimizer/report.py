"""Serialising optimiser results: the results JSON, the actuator file and the figures."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from services.optimizer.constraints import CONSTRAINTS, DesignSettings
from services.optimizer.model import NOMINAL_GEAR_RATIO, motor_at
from services.optimizer.sensitivity import PARAMETERS, SensitivityRow
from services.optimizer.solver import Design, DesignGrid, evaluate_grid

#: The motor emulator's wearable coupling (services/motor_emul/actuator.py
#: DEFAULT_K_C_NM_PER_RAD), chosen there to reproduce the measured 40 Hz torque bandwidth
#: under the emulator's current-loop physics; the torque loop gains are tuned against it.
#: Copied rather than imported so the optimiser does not depend on another service.
EMULATOR_K_C_NM_PER_RAD = 172.0

#: What the paper reports for Fig. 6B (§3.5): body mass → (optimal r_g [m], optimal n).
#: Only these points are given in the text; None where the text gives no value.
PAPER_FIG6B: dict[float, tuple[float | None, float | None]] = {
    10.0: (0.017, 5.9),
    30.0: (None, 10.8),
    100.0: (0.072, 4.2),
}

#: Our motor key → the motor emulator's actuator-file key (services/motor_emul/actuator.py
#: ``ActuatorParams``, whose loader rejects unknown and missing keys).
ACTUATOR_FILE_KEYS = {
    "J_m": "j_m",
    "b_m": "b_m",
    "k_t": "k_t",
    "k_b": "k_b",
    "R": "r_ohm",
    "L": "l_h",
    "V_max": "v_max",
    "I_max": "i_max_a",
    "tau_m_nominal": "tau_m_nominal_nm",
    "tau_m_max": "tau_m_max_nm",
    "mass_kg": "motor_mass_kg",
}


def _finite(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def design_to_dict(design: Design) -> dict[str, Any]:
    return {
        "body_mass_kg": design.body_mass_kg,
        "feasible": design.feasible,
        "gap_radius_m": design.gap_radius_m,
        "gear_ratio": design.gear_ratio,
        "actuator_mass_kg": design.mass_kg,
        "requirements": design.requirements.as_dict(),
        "constraints": {
            name: {
                "value": _finite(s.value),
                "bound": s.bound,
                "sense": s.sense,
                "margin": _finite(s.margin),
                "active": s.active,
            }
            for name, s in design.constraints.items()
        },
        "active": list(design.active),
        "backdrive_rms_nm": design.backdrive_rms_nm,
        "backdrive_peak_nm": design.backdrive_peak_nm,
        "refined": design.refined,
        "objective": design.objective,
        "copper_loss_j_per_cycle": _finite(design.copper_loss_j),
        "message": design.message,
    }


def settings_to_dict(settings: DesignSettings) -> dict[str, Any]:
    traj = settings.trajectory
    return {
        "reference_motor": {**settings.motor.__dict__},
        "controller_gain_v_per_nm": settings.controller_gain,
        "k_c_nm_per_rad": settings.stiffness,
        "k_c_calibrated": settings.k_c is None,
        "calibration": {
            "natural_frequency_hz": settings.calibration_hz,
            "gear_ratio": settings.calibration_gear_ratio,
        },
        "backdrive_metric": settings.backdrive_metric,
        "torque_limit": settings.torque_limit,
        "knee_trajectory": {
            "frequency_hz": traj.frequency_hz,
            "mean_rad": traj.mean_rad,
            "amplitudes_rad": list(traj.amplitudes_rad),
            "phases_rad": list(traj.phases_rad),
        },
        "requirements": {
            "omega_req_rad_s": settings.omega_req,
            "omega_n_req_hz": settings.omega_n_req_hz,
            "tau_b_req_nm": settings.tau_b_req,
            "tau_a_req": "Eq. 2",
        },
        "bounds": {
            "gap_radius_m": list(settings.gap_radius_bounds_m),
            "gear_ratio": list(settings.gear_ratio_bounds),
        },
        "objective": settings.objective,
        "max_actuator_mass_kg": settings.max_actuator_mass_kg,
    }


def sensitivity_to_dict(rows: Sequence[SensitivityRow]) -> list[dict[str, Any]]:
    return [
        {
            "parameter": row.parameter,
            "label": PARAMETERS[row.parameter][0] if row.parameter in PARAMETERS else "baseline",
            "unit": PARAMETERS[row.parameter][1] if row.parameter in PARAMETERS else None,
            "factor": row.factor,
            "value": _finite(row.value),
            "mass_change": row.mass_change,
            "design": design_to_dict(row.design),
        }
        for row in rows
    ]


def results_to_dict(
    designs: Sequence[Design], settings: DesignSettings, elapsed_s: float | None = None
) -> dict[str, Any]:
    return {
        "model": settings_to_dict(settings),
        "elapsed_s": elapsed_s,
        "all_feasible": all(d.feasible for d in designs),
        "designs": [design_to_dict(d) for d in designs],
        "paper_fig6b": {
            f"{mass:g}": {"gap_radius_m": r, "gear_ratio": n}
            for mass, (r, n) in PAPER_FIG6B.items()
        },
    }


def write_json(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2, allow_nan=False) + "\n")


def actuator_file_dict(
    design: Design, settings: DesignSettings, coupling: str = "emulator"
) -> dict[str, float]:
    """The design as a Table-3-style actuator file the motor emulator loads.

    Two entries are not Table 3 scaled as printed, so that the emulator runs the actuator
    the optimiser assumed (docs/optimizer.md, "Running the emulator on a design"):

    * ``i_max_a``: under ``torque_limit="tau_m_max"`` the constraint credits the motor
      with τ_m,max, so the current limit is τ_m,max/k_t (the emulator clamps current, and
      the scaled I_max would cap the output at n·k_t·I_max, about half of that).
    * ``k_c``: ``coupling="emulator"`` writes the emulator's 172 N·m/rad, the cuff its
      physics and the torque loop gains are calibrated for (the cuff belongs to the
      wearer, not to the motor design); ``"optimizer"`` writes the optimiser's k_c, the
      Eq. 8 calibration the constraints were evaluated with.
    """
    if coupling not in ("emulator", "optimizer"):
        raise ValueError(f"coupling must be 'emulator' or 'optimizer', got {coupling!r}")
    motor = motor_at(settings.motor, design.gap_radius_m)
    record: dict[str, float] = {
        "gap_radius_m": design.gap_radius_m,
        "gear_ratio": design.gear_ratio,
    }
    record.update(
        {target: float(getattr(motor, source)) for source, target in ACTUATOR_FILE_KEYS.items()}
    )
    if settings.torque_limit == "tau_m_max":
        record["i_max_a"] = motor.tau_m_max / motor.k_t
    k_c = EMULATOR_K_C_NM_PER_RAD if coupling == "emulator" else settings.stiffness
    # b_c = 0 as in the paper's Eq. 6–9 ("small in practice").
    record.update({"k_c": k_c, "b_c": 0.0})
    return record


# --------------------------------------------------------------------------- figures


def _contour_panel(ax: Any, grid: DesignGrid, design: Design) -> None:
    req = design.requirements
    margins = grid.values.margins(req)
    r_mm, n = grid.gap_radius_m * 1e3, grid.gear_ratio
    x, y = np.meshgrid(r_mm, n, indexing="ij")
    ax.contourf(x, y, ~grid.feasible(req), levels=[0.5, 1.5], colors=["0.85"])
    colours = {
        "torque": "tab:red",
        "speed": "tab:green",
        "bandwidth": "tab:purple",
        "backdrive": "tab:blue",
    }
    labels = {
        "torque": f"τ_a,max = {req.tau_a_req:.1f} N·m",
        "speed": f"ω_max = {req.omega_req:g} rad/s",
        "bandwidth": f"Ω_n = {req.omega_n_req_hz:g} Hz",
        "backdrive": f"τ_b = {req.tau_b_req:g} N·m",
    }
    for name in CONSTRAINTS:
        if np.nanmin(margins[name]) < 0 < np.nanmax(margins[name]):
            ax.contour(x, y, margins[name], levels=[0.0], colors=colours[name], linewidths=1.6)
        ax.plot([], [], color=colours[name], label=labels[name])
    ax.plot(
        design.gap_radius_m * 1e3,
        design.gear_ratio,
        marker="*",
        color="k",
        markersize=13,
        linestyle="none",
        label=f"optimum ({design.gap_radius_m * 1e3:.1f} mm, "
        f"{design.gear_ratio:.2f}:1, {design.mass_kg:.3f} kg)",
    )
    ax.plot(
        39.0,
        NOMINAL_GEAR_RATIO,
        marker="o",
        color="0.3",
        linestyle="none",
        label="paper's actuator (39 mm, 9:1)",
    )
    ax.set_xlabel("gap radius r_g [mm]  (motor mass ∝ r_g)")
    ax.set_ylabel("gear ratio n")
    ax.set_title(f"Constraint contours at {design.body_mass_kg:g} kg (grey: infeasible)")
    ax.legend(fontsize=7, loc="upper right")


def _sweep_panel(ax: Any, designs: Sequence[Design]) -> None:
    ok = [d for d in designs if d.feasible]
    masses = np.array([d.body_mass_kg for d in ok])
    ax.plot(masses, [d.gap_radius_m * 1e3 for d in ok], color="tab:blue", label="r_g (ours)")
    paper_r = [(m, r * 1e3) for m, (r, _) in PAPER_FIG6B.items() if r is not None]
    ax.plot(*zip(*paper_r, strict=True), "s", color="tab:blue", mfc="none", label="r_g (paper)")
    ax.set_xlabel("body mass [kg]")
    ax.set_ylabel("optimal gap radius r_g [mm]", color="tab:blue")
    twin = ax.twinx()
    twin.plot(masses, [d.gear_ratio for d in ok], color="tab:orange", label="n (ours)")
    paper_n = [(m, n) for m, (_, n) in PAPER_FIG6B.items() if n is not None]
    twin.plot(*zip(*paper_n, strict=True), "^", color="tab:orange", mfc="none", label="n (paper)")
    twin.set_ylabel("optimal gear ratio n", color="tab:orange")
    lines = ax.get_legend_handles_labels()
    twin_lines = twin.get_legend_handles_labels()
    ax.legend(lines[0] + twin_lines[0], lines[1] + twin_lines[1], fontsize=7, loc="upper left")
    ax.set_title("Optimal design against body mass (cf. Fig. 6B)")
    ax.grid(alpha=0.3)


def pick_contour_design(designs: Sequence[Design]) -> Design:
    """The design whose contours are drawn: 50 kg (the paper's Fig. 6A) or the closest."""
    feasible = [d for d in designs if d.feasible] or list(designs)
    return min(feasible, key=lambda d: abs(d.body_mass_kg - 50.0))


def _save_single_panel(draw: Any, path: Path, figsize: tuple[float, float]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=figsize)
    draw(ax)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_contours(
    design: Design, settings: DesignSettings, path: Path, grid: DesignGrid | None = None
) -> Path:
    """Fig. 6A alone: the constraint contours at ``design``'s body mass, optimum marked."""
    grid = grid if grid is not None else evaluate_grid(settings)
    return _save_single_panel(lambda ax: _contour_panel(ax, grid, design), path, (7.5, 5.5))


def plot_vs_mass(designs: Sequence[Design], path: Path) -> Path:
    """Fig. 6B alone: optimal r_g and n against body mass, with the paper's points."""
    if not any(d.feasible for d in designs):
        raise ValueError("nothing to plot: no feasible designs")
    return _save_single_panel(lambda ax: _sweep_panel(ax, designs), path, (7.5, 5.0))


def plot_results(
    designs: Sequence[Design], settings: DesignSettings, path: Path, grid: DesignGrid | None = None
) -> Path:
    """Contours at one mass (Fig. 6A) and, for a sweep, r_g and n against mass (Fig. 6B)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not designs:
        raise ValueError("nothing to plot: no designs")
    grid = grid if grid is not None else evaluate_grid(settings)
    sweep = len(designs) > 1
    fig, axes = plt.subplots(1, 2 if sweep else 1, figsize=(13 if sweep else 7, 5.2), squeeze=False)
    _contour_panel(axes[0, 0], grid, pick_contour_design(designs))
    if sweep:
        _sweep_panel(axes[0, 1], designs)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
