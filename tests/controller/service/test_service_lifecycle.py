"""The lifecycle table: every allowed transition works, every other one is refused unchanged."""

from __future__ import annotations

import itertools

import pytest

from controller.service.lifecycle import (COMMAND_TRANSITIONS, TRANSITIONS, IllegalTransition,
                                          Lifecycle, State, check_command)

PAIRS = list(itertools.product(State, State))


def test_the_table_is_the_specified_one():
    assert TRANSITIONS[State.IDLE] == {State.ARMED, State.FAULT}
    assert TRANSITIONS[State.ARMED] == {State.IDLE, State.RUNNING, State.FAULT}
    assert TRANSITIONS[State.RUNNING] == {State.STOPPING, State.FAULT}
    assert TRANSITIONS[State.STOPPING] == {State.ARMED, State.FAULT}
    assert TRANSITIONS[State.FAULT] == {State.IDLE}
    for s in State:
        assert isinstance(TRANSITIONS[s], frozenset)
        if s is not State.FAULT:
            assert State.FAULT in TRANSITIONS[s], f"FAULT must be reachable from {s}"


@pytest.mark.parametrize("src, dst", PAIRS, ids=[f"{a.value}->{b.value}" for a, b in PAIRS])
def test_each_transition_is_allowed_or_refused_without_change(src, dst):
    lc = Lifecycle(src)
    if dst in TRANSITIONS[src]:
        assert lc.transition(dst) is src
        assert lc.state is dst
    else:
        with pytest.raises(IllegalTransition) as info:
            lc.transition(dst)
        assert lc.state is src
        assert src.value in str(info.value) and dst.value in str(info.value)


@pytest.mark.parametrize("state", list(State), ids=lambda s: s.value)
@pytest.mark.parametrize("command", list(COMMAND_TRANSITIONS))
def test_commands_act_from_exactly_one_state(state, command):
    src, dst = COMMAND_TRANSITIONS[command]
    if state is src:
        assert check_command(state, command) is dst
    else:
        with pytest.raises(IllegalTransition, match=f"{command} is possible only in {src.value}"):
            check_command(state, command)


def test_a_full_cycle_through_the_table():
    lc = Lifecycle()
    for nxt in (State.ARMED, State.RUNNING, State.STOPPING, State.ARMED, State.IDLE, State.ARMED,
                State.RUNNING, State.FAULT, State.IDLE):
        lc.transition(nxt)
    assert lc.state is State.IDLE
