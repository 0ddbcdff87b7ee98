"""What the master knows about the CiA 408 valve's device state, and what it asks of it.

One job: follow the valve's status word and EMCY errors, decide when the cyclic path must stop
(any fault state, local control, a valve that does not follow its control word), and produce
the control word, including the fault reset of CiA 408 (the rising edge of bit R at the
DISABLED level).  No I/O: :class:`drivers.canopen.master.CanOpenDriver` feeds it decoded
status words and EMCYs and sends what :attr:`ValveSupervisor.control_word` says.
"""

from __future__ import annotations

from drivers.base import DriverIOError
from drivers.canopen import protocol as P

#: Cycles a fault reset may take to show in the status word before it counts as failed
#: (the reset control word reaches the valve with the next SYNC, its answer one TPDO later).
RESET_CYCLES = 3
#: Cycles a status word may lag the commanded state (the RPDO applies at the next SYNC).
MISMATCH_CYCLES = 2


class ValveSupervisor:
    """The valve's state as reported, its fault reason, the commanded control word."""

    def __init__(self, label: str):
        self.label = label
        self.reset()

    def reset(self) -> None:
        self.state: P.ValveState | None = None
        self.local = False
        self.fault: str | None = None    # reason of the valve's fault (cleared by a reset)
        self.cw = P.CW_DISABLED          # D/H/M of the commanded state
        self.reset_pending = False
        self.resets = 0
        self._reset_cycles = 0
        self._mismatch = 0

    @property
    def control_word(self) -> int:
        return self.cw | (P.CW_RESET_FAULT if self.reset_pending else 0)

    # -- inputs ---------------------------------------------------------------------------
    def on_status_word(self, sw: int) -> bool:
        """A status word from the valve's TPDO; False for a pattern no state has."""
        try:
            self.state = P.ValveState.from_status_word(sw)
        except ValueError:
            return False
        self.local = bool(sw & P.SW_LOCAL)
        return True

    def on_error(self, what: str) -> None:
        """An EMCY of class error from the valve: its fault, with this reason."""
        self.fault = self.fault or what

    # -- commands -------------------------------------------------------------------------
    def request(self, target: P.ValveState) -> None:
        """Command DISABLED, HOLD or ACTIVE.  A faulted valve can only be disabled, and that
        is its reset (TR15 then TR10 from FAULT_HOLD)."""
        state = self.state
        if self.fault or (state is not None and state.is_fault):
            if target is not P.ValveState.DISABLED:
                raise DriverIOError(f"{self.label} is in {state.name if state else 'fault'} "
                                    f"({self.fault}); disable() resets it first")
            self.reset_pending = True
            self._reset_cycles = 0
        self.cw = P.control_word_for(target)
        self._mismatch = 0

    # -- per cycle ------------------------------------------------------------------------
    def check(self) -> None:
        """After each cycle's TPDO: DriverIOError when the valve cannot be driven as commanded."""
        state = self.state
        if state is None:
            return  # nothing reported yet (start-up reads it; a bare cyclic path may not)
        if self.local:
            raise DriverIOError(f"{self.label} is in local control (status word bit 4): it ignores the bus")
        if state.is_fault or state is P.ValveState.NOT_READY:
            if self.reset_pending:
                self._reset_cycles += 1
                if self._reset_cycles <= RESET_CYCLES:
                    return
                self.reset_pending = False  # drop bit R, so that the next reset is an edge again
                raise DriverIOError(f"{self.label} stays in {state.name} after a fault reset"
                                    f" ({self.fault or 'no EMCY received'})")
            self.fault = self.fault or f"{self.label} reports {state.name}"
            raise DriverIOError(f"{self.label} is in {state.name} (status word 0x{state.status_word:04X}): "
                                f"{self.fault}; disable() resets it")
        if self.reset_pending:  # the reset was seen; drop bit R so a later edge can reset again
            self.reset_pending = False
            self.fault = None
            self.resets += 1
        if self.fault:  # an EMCY error the status word does not show (yet)
            raise DriverIOError(f"{self.fault}; valve {state.name}; disable() resets it")
        want = P.control_word_target(self.cw)
        if state is not want:
            self._mismatch += 1
            if self._mismatch > MISMATCH_CYCLES:
                raise DriverIOError(f"{self.label} is {state.name}, commanded {want.name}")
        else:
            self._mismatch = 0

    def health(self) -> dict:
        return {"valve_state": self.state.name if self.state else None, "valve_fault": self.fault,
                "valve_local": self.local}
