"""Enable, disable and fault reset over Zenoh (``exo/{device}/torque/control``), applied by the
control loop.

Only the control loop may touch the leg controllers, so the node declares the queryable
with a channel (no callback) and polls it once per tick: a request is carried out and
answered on the loop's own thread, never blocking a Zenoh thread. Parsing is pure, so a
malformed request is answered with a clear error and never acted on.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from exolink.errors import DecodeError
from services.torque.controller import LegController

ACTIONS = ("enable", "disable", "reset", "status")


class ControlRequestError(DecodeError):
    """A peer's control query that cannot be acted on; the message goes back to it."""


@dataclass
class ControlRequest:
    action: str
    sides: list[str]
    result: dict[str, Any] = field(default_factory=dict)


def parse_request(parameters: str, known_sides: Iterable[str]) -> ControlRequest:
    sides = list(known_sides)
    pairs: dict[str, str] = {}
    for part in filter(None, parameters.split("&")):
        key, sep, value = part.partition("=")
        if not sep:
            raise ControlRequestError(f"parameter {part!r} is not key=value")
        pairs[key] = value
    unknown = set(pairs) - {"action", "side"}
    if unknown:
        raise ControlRequestError(f"unknown parameters {sorted(unknown)}; use action, side")
    action = pairs.get("action", "status")
    if action not in ACTIONS:
        raise ControlRequestError(f"action {action!r} is not one of {', '.join(ACTIONS)}")
    side = pairs.get("side", "all")
    if side != "all" and side not in sides:
        raise ControlRequestError(f"side {side!r} is not driven here; sides: {sides}")
    return ControlRequest(action, sides if side == "all" else [side])


def apply(request: ControlRequest, controllers: dict[str, LegController], now_s: float) -> None:
    """Run on the control loop: carry the request out and fill in its result."""
    for side in request.sides:
        controller = controllers[side]
        if request.action == "enable":
            outcome = controller.request_enable(now_s)
        elif request.action == "disable":
            controller.request_disable()
            outcome = "disabling (fading out)"
        elif request.action == "reset":
            outcome = controller.reset_fault(now_s)
        else:
            outcome = "status"
        request.result[side] = {
            "state": controller.state.name,
            "result": outcome,
            "assist_scale": controller.assist_scale,
        }


def handle(
    parameters: str, controllers: dict[str, LegController], now_s: float
) -> tuple[bool, bytes]:
    """(True, result JSON) or (False, error JSON) for one query's parameters."""
    try:
        request = parse_request(parameters, controllers)
    except ControlRequestError as exc:
        return False, json.dumps({"error": "bad_parameters", "message": str(exc)}).encode()
    apply(request, controllers, now_s)
    return True, json.dumps({"action": request.action, "sides": request.result}).encode()
