"""The Commander's per-arm state machine (FloPE paper, "Commander").

SEARCH ↔ POLLINATE, where POLLINATE = APPROACH (rough localisation: stop ``standoff`` short
of the map's estimate) → SERVO (visual servoing on live estimates) → RUB → RETREAT, then back
to SEARCH (SERVO → APPROACH again when the contact would come too far off the facing the
close views have refined, and another direction is feasible); DONE when nothing is left (or
time ran out); FAILED when the arm faults.
Events outside the table raise :class:`IllegalTransition`.
"""

from __future__ import annotations

from enum import Enum


class State(str, Enum):
    SEARCH = "search"
    APPROACH = "approach"
    SERVO = "servo"
    RUB = "rub"
    RETREAT = "retreat"
    DONE = "done"
    FAILED = "failed"


class IllegalTransition(RuntimeError):
    pass


#: (state, event) -> next state
TRANSITIONS: dict[tuple[State, str], State] = {
    (State.SEARCH, "view"): State.SEARCH,
    (State.SEARCH, "target"): State.APPROACH,
    (State.SEARCH, "finished"): State.DONE,
    (State.APPROACH, "reached"): State.SERVO,
    (State.APPROACH, "unreachable"): State.SEARCH,
    (State.SERVO, "step"): State.SERVO,
    (State.SERVO, "contact"): State.RUB,
    (State.SERVO, "lost"): State.RETREAT,
    (State.SERVO, "unreachable"): State.RETREAT,
    (State.SERVO, "replan"): State.APPROACH,
    (State.RUB, "rubbed"): State.RETREAT,
    (State.RETREAT, "retreated"): State.SEARCH,
}
TERMINAL = (State.DONE, State.FAILED)


class ArmStateMachine:
    def __init__(self, name: str):
        self.name = name
        self.state = State.SEARCH
        self.history: list[tuple[float, State, str, State]] = []

    def on(self, event: str, t: float = 0.0) -> State:
        if event == "fault":
            nxt = State.FAILED
        elif event == "timeout" and self.state not in TERMINAL:
            nxt = State.DONE
        else:
            key = (self.state, event)
            if key not in TRANSITIONS:
                raise IllegalTransition(f"{self.name}: event {event!r} is not allowed in state {self.state.value}")
            nxt = TRANSITIONS[key]
        self.history.append((t, self.state, event, nxt))
        self.state = nxt
        return nxt

    @property
    def finished(self) -> bool:
        return self.state in TERMINAL
