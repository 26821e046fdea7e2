"""The Commander's per-arm state machine on a scripted run."""

import pytest

from flope.commander.states import ArmStateMachine, IllegalTransition, State


def test_scripted_run_search_pollinate_search_done():
    sm = ArmStateMachine("ur5")
    script = [("view", State.SEARCH), ("view", State.SEARCH), ("target", State.APPROACH), ("reached", State.SERVO),
              ("step", State.SERVO), ("step", State.SERVO), ("contact", State.RUB), ("rubbed", State.RETREAT),
              ("retreated", State.SEARCH), ("target", State.APPROACH), ("reached", State.SERVO),
              ("replan", State.APPROACH), ("reached", State.SERVO),
              ("lost", State.RETREAT), ("retreated", State.SEARCH), ("target", State.APPROACH),
              ("unreachable", State.SEARCH), ("finished", State.DONE)]
    for t, (ev, expect) in enumerate(script):
        assert sm.on(ev, float(t)) == expect
    assert sm.finished
    assert [h[2] for h in sm.history] == [e for e, _ in script]


def test_illegal_events_raise():
    sm = ArmStateMachine("a")
    with pytest.raises(IllegalTransition):
        sm.on("contact")          # no contact while searching
    sm.on("target")
    with pytest.raises(IllegalTransition):
        sm.on("rubbed")


def test_fault_and_timeout_from_any_state():
    sm = ArmStateMachine("arm3")
    sm.on("target")
    sm.on("reached")
    assert sm.on("fault") == State.FAILED and sm.finished
    sm2 = ArmStateMachine("arm1")
    sm2.on("target")
    assert sm2.on("timeout") == State.DONE
