"""The driver boundary between the control loop and the rig.

A driver owns the hardware (or the simulated plant) and gives the loop one sample per period
in SI units and takes one valve command per period in volts.  Backends are registered by
name in :mod:`drivers` and imported lazily, so importing this package never imports a vendor
library.

Exception tree::

    DriverError (RuntimeError)
     +-- DriverOpenError        cannot open: missing library, node absent, bad config
     +-- DriverIOError          failed while running: bus-off, lost node, bad frame stream
     +-- DriverTimeout (also TimeoutError)  a sample did not arrive in time

Real-time contract: ``read``, ``write`` and ``health`` may run in the real-time path and must
not block longer than their timeout; ``open``/``close``/``enable``/``hold``/``disable`` are
called off the loop's hot path (but may be called from the loop thread).
"""

from __future__ import annotations

import abc
import enum
import math


class DriverError(RuntimeError):
    """Base of all driver errors."""


class DriverOpenError(DriverError):
    """The driver cannot be opened (missing vendor library, node absent, bad configuration)."""


class DriverIOError(DriverError):
    """The driver failed while running (bus-off, lost node, sensor failure)."""


class DriverTimeout(DriverError, TimeoutError):
    """A sample or acknowledgement did not arrive within its timeout."""


class Valid(enum.IntFlag):
    """Per-channel validity flags of a :class:`Sample`."""

    NONE = 0
    DISP = 1
    ACC = 2
    DP = 4
    ALL = 7


class ValveMode(enum.Enum):
    """What the servo valve is doing, after CiA 408: DISABLED, HOLD, ACTIVE, FAULT."""

    DISABLED = "disabled"
    HOLD = "hold"
    ACTIVE = "active"
    FAULT = "fault"


class Sample:
    """One sample of the rig's sensors in SI units, with its timestamp and validity flags."""

    __slots__ = ("t_s", "disp_m", "acc_m_s2", "dp_pa", "valid", "seq")

    def __init__(self, t_s: float, disp_m: float, acc_m_s2: float, dp_pa: float,
                 valid: int = Valid.ALL, seq: int = 0):
        self.t_s = t_s
        self.disp_m = disp_m
        self.acc_m_s2 = acc_m_s2
        self.dp_pa = dp_pa
        self.valid = int(valid)
        self.seq = seq

    def is_valid(self) -> bool:
        """All channels flagged valid and finite."""
        return (self.valid & Valid.ALL) == Valid.ALL and all(
            math.isfinite(v) for v in (self.disp_m, self.acc_m_s2, self.dp_pa))

    def __repr__(self) -> str:
        return (f"Sample(t_s={self.t_s:.6f}, disp_m={self.disp_m:.6g}, acc_m_s2={self.acc_m_s2:.6g}, "
                f"dp_pa={self.dp_pa:.6g}, valid={self.valid:#x}, seq={self.seq})")


class Driver(abc.ABC):
    """Abstract driver.  Subclasses implement the protected ``_`` hooks; the base keeps the
    public methods and their shared semantics (state checks, command clamping).

    Attributes a loop may rely on:

    * ``rate_hz``: the sample rate the driver was opened for;
    * ``paces_loop``: True when ``read`` blocks until the next hardware sample (driver-paced
      clock policy) or advances simulated time (lockstep);
    * ``lockstep``: True when time is simulated and each ``read`` advances it by one period.
    """

    paces_loop: bool = False
    lockstep: bool = False

    def __init__(self, rate_hz: float = 1000.0, command_limit_v: float | None = None):
        if not rate_hz > 0:
            raise DriverOpenError(f"rate must be > 0 Hz, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        if command_limit_v is None:  # the shipped rig's (drivers/rig.toml valve.command_limit_v)
            from drivers.rig import default_rig
            command_limit_v = default_rig().valve.command_limit_v
        self.command_limit_v = float(command_limit_v)
        self.is_open = False
        self.mode = ValveMode.DISABLED
        #: The hydraulic supply as this driver last commanded it: "on", or "off" after
        #: :meth:`set_hydraulics` (False) succeeded, until it is switched on again.
        self.hydraulics = "on"

    # -- public API ----------------------------------------------------------------------
    def open(self) -> None:
        if self.is_open:
            return
        self._open()
        self.is_open = True

    def close(self) -> None:
        if not self.is_open:
            return
        try:
            self._close()
        finally:
            self.is_open = False
            self.mode = ValveMode.DISABLED

    def read(self, timeout_s: float | None = None) -> Sample:
        """One sample.  Real-time path."""
        self._require_open()
        return self._read(timeout_s)

    def write(self, valve_cmd_v: float) -> None:
        """Send the valve command, clamped to +/- command_limit_v; NaN becomes 0 V.  Real-time path."""
        self._require_open()
        u = float(valve_cmd_v)
        if not math.isfinite(u):
            u = 0.0
        lim = self.command_limit_v
        self._write(lim if u > lim else -lim if u < -lim else u)

    def enable(self) -> None:
        """Valve to ACTIVE: the written command moves the spool."""
        self._require_open()
        self._set_mode(ValveMode.ACTIVE)
        self.mode = ValveMode.ACTIVE

    def hold(self) -> None:
        """Valve to HOLD: the spool goes to its hold setpoint whatever is written."""
        self._require_open()
        self._set_mode(ValveMode.HOLD)
        self.mode = ValveMode.HOLD

    def disable(self) -> None:
        """Valve to DISABLED (failsafe position)."""
        if not self.is_open:
            return
        self._set_mode(ValveMode.DISABLED)
        self.mode = ValveMode.DISABLED

    def set_hydraulics(self, on: bool) -> None:
        """Hydraulic power output: ``False`` is the interlock's hydraulics-off (pump unload /
        supply dump valve); ``True`` re-enables the supply after an operator reset.  The valve
        state is the caller's choice (HOLD or DISABLED) and is not changed here.  The last line
        of defence, so a backend without such an output raises DriverIOError instead of
        pretending.  May run in the real-time path (must not block)."""
        self._require_open()
        self._set_hydraulics(bool(on))
        self.hydraulics = "on" if on else "off"

    def health(self) -> dict:
        """Counters and flags for telemetry: frames, errors, node states.  Real-time path."""
        return {"open": self.is_open, "mode": self.mode.value, "hydraulics": self.hydraulics,
                **self._health()}

    def __enter__(self) -> "Driver":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- hooks ---------------------------------------------------------------------------
    @abc.abstractmethod
    def _open(self) -> None: ...

    @abc.abstractmethod
    def _close(self) -> None: ...

    @abc.abstractmethod
    def _read(self, timeout_s: float | None) -> Sample: ...

    @abc.abstractmethod
    def _write(self, valve_cmd_v: float) -> None: ...

    @abc.abstractmethod
    def _set_mode(self, mode: ValveMode) -> None: ...

    def _set_hydraulics(self, on: bool) -> None:
        # Without an output there is nothing to switch on; switching off must not pretend.
        if not on:
            raise DriverIOError(f"{type(self).__name__} has no hydraulics-off output")

    def _health(self) -> dict:
        return {}

    def _checked_hold_setpoint(self, hold_setpoint_v: float) -> float:
        """A hold setpoint inside the command limit (the rig's), else DriverOpenError."""
        v = float(hold_setpoint_v)
        if not (math.isfinite(v) and abs(v) <= self.command_limit_v):
            raise DriverOpenError(f"hold_setpoint_v = {hold_setpoint_v} V is outside the command limit "
                                  f"+/-{self.command_limit_v:g} V")
        return v

    def _require_open(self) -> None:
        if not self.is_open:
            raise DriverIOError(f"{type(self).__name__} is not open")
