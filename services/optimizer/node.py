"""Optimizer node: a stateless, cached Zenoh queryable for minimum-mass actuator designs.

``get exo/{device}/optimizer/design?mass=45`` replies with the JSON of one design (the same
object as an entry of ``exo optimize --out``'s ``designs`` list, plus the model
settings). Bad parameters get a JSON error reply via ``reply_err``. Answers depend only
on the mass and the config, so they are memoised with an LRU cache of
``optimizer.cache_size`` entries. The solver (scipy) and the constraint grid are loaded
at the first query, not at start-up: 1.3 s of CPU that a stack which never asks for a
design would pay on every run (docs/performance.md). That first reply takes as long.
"""

from __future__ import annotations

import json
import logging
import math
import threading
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import zenoh

from exolink.config import ExoConfig, OptimizerConfig
from exolink.errors import ConfigError
from exolink.node import NodeRuntime
from services.optimizer.constraints import DesignSettings, requirements_for_mass
from services.optimizer.model import NORMATIVE_KNEE_FLEXION

if TYPE_CHECKING:
    from services.optimizer.solver import DesignGrid

log = logging.getLogger("exo.optimizer")

ALLOWED_PARAMETERS = frozenset({"mass"})


def settings_from_config(config: OptimizerConfig) -> DesignSettings:
    return DesignSettings(
        controller_gain=config.controller_gain_v_per_nm,
        k_c=config.k_c_nm_per_rad,
        calibration_hz=config.calibration_hz,
        backdrive_metric=config.backdrive_metric,
        torque_limit=config.torque_limit,
        trajectory=NORMATIVE_KNEE_FLEXION.at_frequency(config.knee_frequency_hz),
    )


def parse_parameters(parameters: str) -> float:
    """``"mass=45"`` → 45.0. Zenoh separates parameters with ';'; '&' is accepted too."""
    pairs: dict[str, str] = {}
    for item in parameters.replace("&", ";").split(";"):
        if not item.strip():
            continue
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep:
            raise ConfigError(f"parameter {item!r} must look like key=value")
        if key not in ALLOWED_PARAMETERS:
            raise ConfigError(f"unknown parameter {key!r}; expected only 'mass'")
        if key in pairs:
            raise ConfigError(f"parameter {key!r} given twice")
        pairs[key] = value.strip()
    if "mass" not in pairs:
        raise ConfigError("missing parameter: mass (e.g. exo/{device}/optimizer/design?mass=45)")
    try:
        mass = float(pairs["mass"])
    except ValueError as exc:
        raise ConfigError(f"mass {pairs['mass']!r} is not a number") from exc
    if not math.isfinite(mass):
        raise ConfigError(f"mass {pairs['mass']!r} must be finite")
    return mass


class DesignResponder:
    """Turns query parameters into reply payloads; no Zenoh state, so it is testable alone."""

    def __init__(
        self, settings: DesignSettings, cache_size: int, grid: DesignGrid | None = None
    ) -> None:
        from services.optimizer.report import settings_to_dict
        from services.optimizer.solver import evaluate_grid

        self.settings = settings
        self.grid = grid if grid is not None else evaluate_grid(settings)
        self._model = settings_to_dict(settings)
        self.design_json = lru_cache(maxsize=cache_size)(self._design_json)
        self.answered = 0
        self.errors = 0

    def _design_json(self, mass: float) -> bytes:
        from services.optimizer.report import design_to_dict
        from services.optimizer.solver import optimize_mass

        design = optimize_mass(mass, self.settings, self.grid)
        return json.dumps(
            {**design_to_dict(design), "model": self._model}, allow_nan=False
        ).encode()

    def respond(self, parameters: str) -> tuple[bool, bytes]:
        """(True, design JSON) or (False, error JSON)."""
        try:
            mass = parse_parameters(parameters)
            requirements_for_mass(mass, self.settings)  # validates the range
        except ConfigError as exc:
            self.errors += 1
            return False, json.dumps(
                {"error": "bad_parameters", "message": str(exc), "parameters": parameters}
            ).encode()
        self.answered += 1
        return True, self.design_json(mass)

    def on_query(self, query: zenoh.Query) -> None:
        parameters = str(query.parameters)
        try:
            ok, payload = self.respond(parameters)
        except Exception as exc:  # noqa: BLE001 - a querier must hear about our failures
            log.exception("optimizer failed on %r", parameters)
            query.reply_err(
                json.dumps(
                    {"error": "internal", "message": repr(exc), "parameters": parameters}
                ).encode()
            )
            return
        if ok:
            query.reply(query.key_expr, payload)
        else:
            query.reply_err(payload)

    def metrics(self) -> dict[str, Any]:
        info = self.design_json.cache_info()
        return {
            "answered": self.answered,
            "errors": self.errors,
            "cache_hits": info.hits,
            "cache_misses": info.misses,
            "k_c_nm_per_rad": self.settings.stiffness,
        }


class LazyResponder:
    """Builds the :class:`DesignResponder` at the first query (see the module docstring)."""

    def __init__(self, settings: DesignSettings, cache_size: int) -> None:
        self.settings = settings
        self._cache_size = cache_size
        self._responder: DesignResponder | None = None
        self._lock = threading.Lock()

    def responder(self) -> DesignResponder:
        with self._lock:
            if self._responder is None:
                log.info("loading the solver and the constraint grid (first query)")
                self._responder = DesignResponder(self.settings, self._cache_size)
            return self._responder

    def on_query(self, query: zenoh.Query) -> None:
        self.responder().on_query(query)

    def metrics(self) -> dict[str, Any]:
        if self._responder is None:
            return {
                "answered": 0,
                "errors": 0,
                "cache_hits": 0,
                "cache_misses": 0,
                "k_c_nm_per_rad": self.settings.stiffness,
                "solver_loaded": False,
            }
        return {**self._responder.metrics(), "solver_loaded": True}


def main(config: ExoConfig) -> int:
    responder = LazyResponder(settings_from_config(config.optimizer), config.optimizer.cache_size)
    with NodeRuntime("optimizer", config) as rt:
        queryable = rt.session.declare_queryable(rt.keys.optimizer_design, responder.on_query)
        try:
            rt.ready()
            log.info(
                "optimizer answering %s?mass=KG (k_c = %.2f N·m/rad)",
                rt.keys.optimizer_design,
                responder.settings.stiffness,
            )
            rt.wait_for_stop()
        finally:
            queryable.undeclare()
            rt.metrics.update(responder.metrics())
    return 0
