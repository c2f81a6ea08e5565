"""The torque service's safety state machine, as data.

DISABLED → CALIBRATING (enter motor mode, set zero) → STANDBY → ASSIST, and FAULT
from anywhere. The table below is the whole truth: a transition not listed raises
:class:`IllegalTransitionError` and leaves the state unchanged. FAULT is latched
until an explicit reset, because a clinician must see and clear every fault.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from exolink.errors import IllegalTransitionError
from exolink.messages import AssistState

S = AssistState

TRANSITIONS: dict[AssistState, frozenset[AssistState]] = {
    S.DISABLED: frozenset({S.CALIBRATING, S.FAULT}),
    S.CALIBRATING: frozenset({S.STANDBY, S.DISABLED, S.FAULT}),
    S.STANDBY: frozenset({S.ASSIST, S.DISABLED, S.FAULT}),
    S.ASSIST: frozenset({S.STANDBY, S.DISABLED, S.FAULT}),
    S.FAULT: frozenset({S.DISABLED}),
}

# States in which a non-zero torque may ever be commanded.
TORQUE_ALLOWED = frozenset({S.ASSIST})


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    t_s: float
    side: str
    from_state: str
    to_state: str
    reason: str


@dataclass
class SafetyStateMachine:
    side: str
    state: AssistState = S.DISABLED
    events: list[SafetyEvent] = field(default_factory=list)
    on_transition: Callable[[SafetyEvent], None] | None = None

    def transition(self, t_s: float, target: AssistState, reason: str) -> None:
        if target == self.state:
            return
        if target not in TRANSITIONS[self.state]:
            raise IllegalTransitionError(
                f"{self.side}: {self.state.name} → {target.name} is not allowed ({reason})"
            )
        event = SafetyEvent(t_s, self.side, self.state.name, target.name, reason)
        self.state = target
        self.events.append(event)
        if self.on_transition is not None:
            self.on_transition(event)

    def fault(self, t_s: float, reason: str) -> None:
        if self.state != S.FAULT:
            self.transition(t_s, S.FAULT, reason)

    @property
    def torque_allowed(self) -> bool:
        return self.state in TORQUE_ALLOWED
