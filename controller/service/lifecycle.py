"""The service lifecycle: states and the explicit table of allowed transitions.

::

    IDLE --arm--> ARMED --start--> RUNNING --stop / end of motion--> STOPPING --ramp done--> ARMED
      ^             |
      +---disarm----+
    any state --trip / abort--> FAULT --reset (cause gone)--> IDLE

* IDLE: driver open, sensors live, valve DISABLED; nothing moves.
* ARMED: valve enabled in HOLD (holding position); a loaded motion may start.
* RUNNING: the controller is stepped every period and its command drives the valve.
* STOPPING: program stop: the reference is ramped to zero, then held, then the valve goes
  to HOLD and the state returns to ARMED.
* FAULT: interlock: valve HOLD or DISABLED, hydraulics-off flag raised; only an operator
  ``reset`` leaves it, and only once the cause is gone.

Pure: no I/O, no clock.  :meth:`Lifecycle.transition` may run in the real-time path (it
allocates nothing unless it raises).
"""

from __future__ import annotations

import enum


class State(enum.Enum):
    IDLE = "IDLE"
    ARMED = "ARMED"
    RUNNING = "RUNNING"
    STOPPING = "STOPPING"
    FAULT = "FAULT"

    @property
    def code(self) -> int:
        """Small integer for recordings (see STATE_CODES)."""
        return STATE_CODES[self]


#: The allowed transitions; anything not listed is refused.  FAULT is reachable from every
#: other state; FAULT -> FAULT is not a transition (a second trip while faulted is recorded
#: but changes no state).
TRANSITIONS: dict[State, frozenset[State]] = {
    State.IDLE: frozenset({State.ARMED, State.FAULT}),
    State.ARMED: frozenset({State.IDLE, State.RUNNING, State.FAULT}),
    State.RUNNING: frozenset({State.STOPPING, State.FAULT}),
    State.STOPPING: frozenset({State.ARMED, State.FAULT}),
    State.FAULT: frozenset({State.IDLE}),
}

STATE_CODES: dict[State, int] = {s: i for i, s in enumerate(State)}
STATES_BY_CODE: dict[int, State] = {i: s for s, i in STATE_CODES.items()}

#: States in which the valve may be driven by the controller.
MOVING = frozenset({State.RUNNING, State.STOPPING})


_COMMAND_TRANSITIONS: dict[str, tuple[State, State]] = {}


def command_transitions() -> dict[str, tuple[State, State]]:
    """Operator commands that change state: command -> (the one state it acts from, target),
    derived from the command table (``commands.py``, which itself needs :class:`State`, so it
    is read on first use).  ``abort`` is not here: it goes to FAULT from any state."""
    if not _COMMAND_TRANSITIONS:
        from controller.service.commands import command_transitions as derive
        _COMMAND_TRANSITIONS.update(derive())
    return _COMMAND_TRANSITIONS


def __getattr__(name: str):
    if name == "COMMAND_TRANSITIONS":
        return command_transitions()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class IllegalTransition(ValueError):
    """A transition not in :data:`TRANSITIONS` was requested; the state is unchanged."""

    def __init__(self, current: State, requested: State, command: str | None = None):
        self.current = current
        self.requested = requested
        self.command = command
        if command is not None:
            src = command_transitions()[command][0]
            msg = f"{command} is possible only in {src.value} (state is {current.value})"
        else:
            allowed = ", ".join(sorted(s.value for s in TRANSITIONS[current])) or "none"
            msg = (f"cannot go from {current.value} to {requested.value} "
                   f"(allowed from {current.value}: {allowed})")
        super().__init__(msg)


def check_command(current: State, command: str) -> State:
    """The target state of operator ``command`` from ``current``, or IllegalTransition."""
    src, dst = command_transitions()[command]
    if current is not src or dst not in TRANSITIONS[current]:
        raise IllegalTransition(current, dst, command)
    return dst


class Lifecycle:
    """The current state and its transition check.  Not thread-safe by itself: only the loop
    thread calls :meth:`transition`; other threads read :attr:`state` (an atomic reference)."""

    __slots__ = ("state",)

    def __init__(self, initial: State = State.IDLE):
        self.state = initial

    @staticmethod
    def allowed(current: State, requested: State) -> bool:
        return requested in TRANSITIONS[current]

    def can(self, requested: State) -> bool:
        return requested in TRANSITIONS[self.state]

    def transition(self, requested: State) -> State:
        """Move to ``requested`` and return the previous state, or raise IllegalTransition
        and change nothing."""
        current = self.state
        if requested not in TRANSITIONS[current]:
            raise IllegalTransition(current, requested)
        self.state = requested
        return current


__all__ = ["State", "TRANSITIONS", "COMMAND_TRANSITIONS", "check_command", "STATE_CODES", "STATES_BY_CODE", "MOVING", "Lifecycle",
           "IllegalTransition"]
