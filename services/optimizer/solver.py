"""Minimum-mass actuator design (Eq. 1): a vectorised (r_g, n) grid, then a 1-D root solve.

Why the refinement is one-dimensional: the objective (motor mass ∝ r_g) does not depend
on n, the stall torque is exactly linear in n, and the other three constraints only get
worse as n grows (speed ∝ 1/n, Ω_n falls with n, backdrive rises with n). So for a given
r_g the best gear ratio is the smallest one that meets the torque requirement,
n_lo(r_g) = τ_a,req / (τ_a,max/n), and a radius is feasible exactly when the remaining
margins at (r_g, n_lo(r_g)) are all ≥ 0. The optimum is the smallest such r_g: the root
of φ(r_g) = min(speed, bandwidth, backdrive margins at n_lo), found with ``brentq`` in
the bracket the grid provides. Torque is therefore always active at the optimum, together
with whichever constraint φ's root sits on. If φ's monotonicity assumption ever fails (the
grid has a feasible cell the 1-D search cannot reach), the grid point is returned and
flagged ``refined=False``.

With ``settings.objective == "energy"`` (beyond the paper, see ``energy.py``) the copper
loss is not monotonic in n, so the 1-D argument does not apply: the feasible grid cell
of least loss is refined by a few rounds of zooming, finer grids around it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import brentq

from services.optimizer.constraints import (
    CONSTRAINTS,
    ConstraintValues,
    DesignSettings,
    Requirements,
    backdrive_torque,
    evaluate,
    requirements_for_mass,
    torque_per_gear_ratio,
)
from services.optimizer.energy import cycle_copper_loss

#: A constraint whose relative margin is within this of zero is reported as active.
ACTIVE_TOLERANCE = 1e-3
_FEASIBLE_SLACK = 1e-9
_SCAN_POINTS = 257
_ZOOM_POINTS = 61
_ZOOM_ROUNDS = 4


@dataclass(frozen=True)
class ConstraintStatus:
    name: str
    value: float
    bound: float
    sense: str  # ">=" (value must reach the bound) or "<=" (must stay under it)
    margin: float  # relative, >= 0 when satisfied
    active: bool


@dataclass(frozen=True)
class Design:
    """The optimum for one body mass, or the best compromise when none exists."""

    requirements: Requirements
    feasible: bool
    gap_radius_m: float
    gear_ratio: float
    mass_kg: float
    constraints: dict[str, ConstraintStatus]
    active: tuple[str, ...]
    message: str
    refined: bool
    backdrive_rms_nm: float
    backdrive_peak_nm: float
    copper_loss_j: float = math.nan  # energy.py: ∫R·I² dt over one gait cycle
    objective: str = "mass"

    @property
    def body_mass_kg(self) -> float:
        return self.requirements.body_mass_kg


@dataclass(frozen=True)
class DesignGrid:
    """Constraint values on a rectangular (r_g, n) grid; rows are radii, columns gear ratios.

    Only the torque requirement depends on body mass, so one grid serves every mass.
    """

    gap_radius_m: np.ndarray
    gear_ratio: np.ndarray
    values: ConstraintValues

    def feasible(self, req: Requirements) -> np.ndarray:
        margins = self.values.margins(req)
        return np.logical_and.reduce([margins[name] >= 0 for name in CONSTRAINTS])


def evaluate_grid(settings: DesignSettings, shape: tuple[int, int] = (231, 291)) -> DesignGrid:
    (r_lo, r_hi), (n_lo, n_hi) = settings.gap_radius_bounds_m, settings.gear_ratio_bounds
    radii = np.linspace(r_lo, r_hi, shape[0])
    ratios = np.linspace(n_lo, n_hi, shape[1])
    values = evaluate(settings, radii[:, None], ratios[None, :])
    return DesignGrid(gap_radius_m=radii, gear_ratio=ratios, values=values)


def _coarse_optimum(grid: DesignGrid, req: Requirements) -> tuple[int, int] | None:
    feasible = grid.feasible(req)
    rows = np.flatnonzero(feasible.any(axis=1))
    if rows.size == 0:
        return None
    row = int(rows[0])
    return row, int(np.flatnonzero(feasible[row])[0])


def _along_torque_curve(
    settings: DesignSettings, req: Requirements, radii: np.ndarray
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """φ(r_g), n_lo(r_g) and the individual margins along the torque-active curve."""
    n_min, n_max = settings.gear_ratio_bounds
    n_needed = req.tau_a_req / torque_per_gear_ratio(settings, radii)
    n = np.clip(n_needed, n_min, n_max)
    margins = evaluate(settings, radii, n).margins(req)
    # Torque is met by construction (its margin is 0 up to rounding) unless n_lo would
    # exceed n_max; measure it by that headroom so φ's sign is not decided by rounding.
    margins["torque"] = n_max / n_needed - 1.0
    phi = np.minimum.reduce([margins[name] for name in CONSTRAINTS])
    return phi, n, margins


def _status(
    settings: DesignSettings, req: Requirements, r: float, n: float
) -> tuple[dict[str, ConstraintStatus], float, float, float]:
    values = evaluate(settings, r, n)
    margins = values.margins(req)
    table = {
        "torque": (float(values.tau_a_max), req.tau_a_req, ">="),
        "speed": (float(values.omega_max), req.omega_req, ">="),
        "bandwidth": (float(values.omega_n_hz), req.omega_n_req_hz, ">="),
        "backdrive": (float(values.tau_b), req.tau_b_req, "<="),
    }
    status = {
        name: ConstraintStatus(
            name=name,
            value=value,
            bound=bound,
            sense=sense,
            margin=float(margins[name]),
            active=abs(float(margins[name])) <= ACTIVE_TOLERANCE,
        )
        for name, (value, bound, sense) in table.items()
    }
    rms = float(backdrive_torque(settings, r, n, "rms"))
    peak = float(backdrive_torque(settings, r, n, "peak"))
    return status, float(values.mass_kg), rms, peak


def _make_design(
    settings: DesignSettings,
    req: Requirements,
    r: float,
    n: float,
    *,
    feasible: bool,
    refined: bool,
    message: str = "",
) -> Design:
    status, mass, rms, peak = _status(settings, req, r, n)
    active = [name for name, s in status.items() if s.active]
    (r_lo, r_hi), (n_lo, n_hi) = settings.gap_radius_bounds_m, settings.gear_ratio_bounds
    for label, value, lo, hi in (("gap_radius", r, r_lo, r_hi), ("gear_ratio", n, n_lo, n_hi)):
        if math.isclose(value, lo, rel_tol=1e-9):
            active.append(f"{label}_min")
        elif math.isclose(value, hi, rel_tol=1e-9):
            active.append(f"{label}_max")
    budget = settings.max_actuator_mass_kg
    if budget is not None and math.isclose(mass, budget, rel_tol=ACTIVE_TOLERANCE):
        active.append("mass_budget")
    if feasible and not message:
        message = f"optimal ({settings.objective}); active: {', '.join(active) or 'none'}"
    loss = float(cycle_copper_loss(settings.motor, settings.trajectory, req.body_mass_kg, r, n))
    return Design(
        requirements=req,
        feasible=feasible,
        gap_radius_m=float(r),
        gear_ratio=float(n),
        mass_kg=mass,
        constraints=status,
        active=tuple(active),
        message=message,
        refined=refined,
        backdrive_rms_nm=rms,
        backdrive_peak_nm=peak,
        copper_loss_j=loss,
        objective=settings.objective,
    )


def _describe_infeasible(settings: DesignSettings, req: Requirements) -> Design:
    (r_lo, r_hi), (n_lo, n_hi) = settings.gap_radius_bounds_m, settings.gear_ratio_bounds
    radii = np.linspace(r_lo, r_hi, 4 * _SCAN_POINTS)
    phi, n, margins = _along_torque_curve(settings, req, radii)
    best = int(np.argmax(phi))
    failing = [name for name in CONSTRAINTS if margins[name][best] < 0]
    design = _make_design(
        settings, req, float(radii[best]), float(n[best]), feasible=False, refined=False
    )
    details = "; ".join(
        f"{name} {design.constraints[name].value:.4g} {'<' if name != 'backdrive' else '>'} "
        f"required {design.constraints[name].bound:.4g} (margin {100 * margins[name][best]:+.1f} %)"
        for name in failing
    )
    if failing == ["torque"]:
        why = (
            f"the torque requirement {req.tau_a_req:.3g} N·m cannot be met with "
            f"r_g ≤ {r_hi:g} m and n ≤ {n_hi:g}"
        )
    else:
        others = [name for name in failing if name != "torque"]
        plural = "s" if len(others) > 1 else ""
        if "torque" in failing:
            why = (
                f"the torque requirement {req.tau_a_req:.3g} N·m needs n > {n_hi:g}, and the "
                f"{' and '.join(others)} constraint{plural} fail{'' if plural else 's'} too"
            )
        else:
            why = (
                f"the {' and '.join(others)} constraint{plural} cannot be met together "
                f"with the torque requirement {req.tau_a_req:.3g} N·m"
            )
    message = (
        f"no feasible design for {req.body_mass_kg:g} kg within r_g ∈ [{r_lo:g}, "
        f"{r_hi:g}] m, n ∈ [{n_lo:g}, {n_hi:g}]: {why}. Best compromise r_g = "
        f"{radii[best]:.4f} m, "
        f"n = {n[best]:.2f}: {details}"
    )
    return replace(design, message=message)


def optimize_mass(
    body_mass_kg: float, settings: DesignSettings | None = None, grid: DesignGrid | None = None
) -> Design:
    """The best feasible design for one body mass under ``settings.objective`` (the
    lightest by default; see the module docstring)."""
    settings = settings or DesignSettings()
    req = requirements_for_mass(body_mass_kg, settings)
    grid = grid if grid is not None else evaluate_grid(settings)
    if settings.objective == "energy":
        return _optimize_energy(settings, req, grid)
    design = _optimize_lightest(settings, req, grid)
    budget = settings.max_actuator_mass_kg
    if design.feasible and budget is not None and design.mass_kg > budget * (1 + _FEASIBLE_SLACK):
        return replace(
            design,
            feasible=False,
            message=(
                f"no feasible design for {req.body_mass_kg:g} kg: the lightest one weighs "
                f"{design.mass_kg:.3f} kg, over the {budget:g} kg actuator mass budget"
            ),
        )
    return design


def _within_budget(settings: DesignSettings, mass_kg: np.ndarray) -> np.ndarray:
    budget = settings.max_actuator_mass_kg
    return np.ones(np.shape(mass_kg), bool) if budget is None else mass_kg <= budget


def _optimize_energy(settings: DesignSettings, req: Requirements, grid: DesignGrid) -> Design:
    """Least copper loss over the feasible set (and the mass budget), by zooming grids."""
    lightest = _optimize_lightest(settings, req, grid)
    if not lightest.feasible:
        return replace(lightest, objective="energy")
    (r_lo, r_hi), (n_lo, n_hi) = settings.gap_radius_bounds_m, settings.gear_ratio_bounds
    if settings.max_actuator_mass_kg is not None:
        r_hi = min(
            r_hi,
            settings.motor.gap_radius_m * settings.max_actuator_mass_kg / settings.motor.mass_kg,
        )
    if r_hi < lightest.gap_radius_m:
        return _optimize_lightest_over_budget(settings, req, lightest)
    # The lightest design is feasible by construction: it seeds the search, so a budget
    # that leaves no feasible grid cell still has an answer.
    best_r, best_n = lightest.gap_radius_m, lightest.gear_ratio
    best_loss = float(
        cycle_copper_loss(settings.motor, settings.trajectory, req.body_mass_kg, best_r, best_n)
    )
    radii, ratios = np.linspace(r_lo, r_hi, grid.gap_radius_m.size), grid.gear_ratio
    for _ in range(_ZOOM_ROUNDS + 1):
        values = evaluate(settings, radii[:, None], ratios[None, :])
        margins = values.margins(req)
        ok = np.logical_and.reduce([margins[name] >= 0 for name in CONSTRAINTS])
        ok &= _within_budget(settings, np.broadcast_to(values.mass_kg, ok.shape))
        loss = cycle_copper_loss(
            settings.motor, settings.trajectory, req.body_mass_kg, radii[:, None], ratios[None, :]
        )
        loss = np.where(ok, loss, np.inf)
        i, j = np.unravel_index(int(np.argmin(loss)), loss.shape)
        if math.isfinite(loss[i, j]) and loss[i, j] < best_loss:
            best_r, best_n, best_loss = float(radii[i]), float(ratios[j]), float(loss[i, j])
        dr = 2.0 * (radii[1] - radii[0])
        dn = 2.0 * (ratios[1] - ratios[0])
        radii = np.linspace(max(r_lo, best_r - dr), min(r_hi, best_r + dr), _ZOOM_POINTS)
        ratios = np.linspace(max(n_lo, best_n - dn), min(n_hi, best_n + dn), _ZOOM_POINTS)
    return _make_design(settings, req, best_r, best_n, feasible=True, refined=True)


def _optimize_lightest_over_budget(
    settings: DesignSettings, req: Requirements, lightest: Design
) -> Design:
    return replace(
        lightest,
        feasible=False,
        objective="energy",
        message=(
            f"no feasible design for {req.body_mass_kg:g} kg: the lightest one weighs "
            f"{lightest.mass_kg:.3f} kg, over the {settings.max_actuator_mass_kg:g} kg actuator "
            "mass budget"
        ),
    )


def _optimize_lightest(settings: DesignSettings, req: Requirements, grid: DesignGrid) -> Design:
    (r_lo, r_hi) = settings.gap_radius_bounds_m
    coarse = _coarse_optimum(grid, req)
    # Scan up to the coarse optimum (the root lies below it), or the whole range.
    r_top = float(grid.gap_radius_m[coarse[0]]) if coarse is not None else r_hi
    radii = np.linspace(r_lo, r_top, _SCAN_POINTS)
    phi, n_curve, _ = _along_torque_curve(settings, req, radii)
    ok = np.flatnonzero(phi >= 0)
    if ok.size == 0:
        if coarse is None:
            return _describe_infeasible(settings, req)
        row, col = coarse
        return _make_design(
            settings,
            req,
            float(grid.gap_radius_m[row]),
            float(grid.gear_ratio[col]),
            feasible=True,
            refined=False,
        )
    first = int(ok[0])
    if first == 0:
        return _make_design(settings, req, r_lo, float(n_curve[0]), feasible=True, refined=True)

    def phi_at(r: float) -> float:
        return float(_along_torque_curve(settings, req, np.array([r]))[0][0])

    lo, hi = float(radii[first - 1]), float(radii[first])
    root = brentq(phi_at, lo, hi, xtol=1e-13, rtol=4 * np.finfo(float).eps)
    # brentq may land a hair on the infeasible side; creep towards the feasible end.
    step = 1e-13
    while phi_at(root) < -_FEASIBLE_SLACK and root < hi:
        root, step = min(hi, root + step), step * 4.0
    n_root = float(_along_torque_curve(settings, req, np.array([root]))[1][0])
    return _make_design(settings, req, root, n_root, feasible=True, refined=True)


def sweep(
    masses: Iterable[float],
    settings: DesignSettings | None = None,
    *,
    on_progress: Callable[[Design], None] | None = None,
) -> list[Design]:
    """Optimise every body mass in ``masses``, sharing one constraint grid."""
    settings = settings or DesignSettings()
    grid = evaluate_grid(settings)
    designs = []
    for mass in masses:
        design = optimize_mass(float(mass), settings, grid)
        designs.append(design)
        if on_progress is not None:
            on_progress(design)
    return designs
