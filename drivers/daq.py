"""Analog rig over an NI-DAQmx card (``nidaqmx``), hardware-timed single-point.

* AO ``valve_channel``: the servo-valve amplifier's command, +/- the rig's
  ``valve.full_scale_v``;
* AI ``disp_channel``, ``acc_channel``, ``dp_channel``: LVDT, accelerometer and Delta-P
  conditioners, each scaled linearly ``value_si = (volts - offset_v) * per_v`` with the
  sensitivity (range over full scale) and zero offset of the rig description
  (:mod:`drivers.rig`, ``[sensors]``);
* optional DO ``enable_line``: the valve amplifier's enable input (high in HOLD and ACTIVE);
* optional DO ``hydraulics_line``: the hydraulic supply's permission, wired to the power
  unit's unloading or dump valve (high = supply on; low, or a dead PC, = supply dumped).
  ``set_hydraulics(False)`` drives it low.  It is raised at ``open`` and dropped at ``close``:
  the supply is on only while the service supervises the table.

The AI task runs a hardware-timed single-point sample clock at ``rate_hz``; the AO task is
clocked by ``/<device>/ai/SampleClock``, so a command written after sample k is output on
clock k+1 -- the same one-period transport the CAN valve's synchronous RPDO has.  ``read``
blocks until the next sample clock, so the card can pace the loop (``paces_loop = True``).

``nidaqmx`` is imported lazily in ``open``: importing this module never needs NI's runtime,
and a missing library or runtime is a :class:`DriverOpenError` that says so.  **The hardware
path is untested** (no card or NI runtime in CI); the scaling and channel mapping below are
pure functions with tests, and the driver's calls into nidaqmx (channels, scaling, the
enable and hydraulics lines) are tested against a stand-in for NI's library at that
boundary (tests/test_daq_scaling.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.base import Driver, DriverIOError, DriverOpenError, DriverTimeout, Sample, Valid, ValveMode
from drivers.rig import Rig, default_rig

#: The analog input range of NI's multifunction cards tops out at +/-10 V.
CARD_MAX_INPUT_V = 10.0

TERMINAL_CONFIGS = ("differential", "rse", "nrse", "pseudo_differential", "default")
#: nidaqmx TerminalConfiguration member names, newest first (the enum was renamed in 0.6).
_TERMINAL_NAMES = {"differential": ("DIFF", "DIFFERENTIAL"), "rse": ("RSE",), "nrse": ("NRSE",),
                   "pseudo_differential": ("PSEUDO_DIFF", "PSEUDODIFFERENTIAL"),
                   "default": ("DEFAULT",)}


@dataclass(frozen=True, slots=True)
class LinearScale:
    """Volts <-> SI for one channel: ``si = (volts - offset_v) * per_v`` (calibration gain and offset)."""

    per_v: float
    offset_v: float = 0.0

    def __post_init__(self):
        if not (math.isfinite(self.per_v) and self.per_v != 0.0 and math.isfinite(self.offset_v)):
            raise DriverOpenError(f"scale needs a finite non-zero per_v and a finite offset_v, got "
                                  f"{self.per_v}, {self.offset_v}")

    def to_si(self, volts: float) -> float:
        return (volts - self.offset_v) * self.per_v

    def to_volts(self, si: float) -> float:
        return si / self.per_v + self.offset_v


@dataclass(frozen=True, slots=True)
class ChannelMap:
    """Which physical channel carries which signal, and how it is scaled."""

    valve: str
    disp: str
    acc: str
    dp: str
    disp_scale: LinearScale
    acc_scale: LinearScale
    dp_scale: LinearScale
    valve_scale: LinearScale            # command [V] -> AO volts: volts = cmd / per_v + offset_v
    enable_line: str = ""
    hydraulics_line: str = ""
    output_limit_v: float = 10.0        # the AO range: the amplifier input's full scale

    @property
    def ai_channels(self) -> tuple[str, str, str]:
        """AI channel order of the task, which is the order of the samples a read returns."""
        return (self.disp, self.acc, self.dp)

    def samples_to_si(self, volts) -> tuple[float, float, float]:
        """(disp m, acc m/s^2, dp Pa) from the AI volts in :attr:`ai_channels` order."""
        return (self.disp_scale.to_si(volts[0]), self.acc_scale.to_si(volts[1]), self.dp_scale.to_si(volts[2]))

    def command_to_volts(self, valve_cmd_v: float) -> float:
        """AO volts for a valve command, clamped to the output range."""
        v = self.valve_scale.to_volts(valve_cmd_v)
        lim = self.output_limit_v
        return lim if v > lim else -lim if v < -lim else v


def build_channel_map(device: str, valve_channel: str, disp_channel: str, acc_channel: str,
                      dp_channel: str, disp_m_per_v: float, acc_m_s2_per_v: float, dp_pa_per_v: float,
                      disp_offset_v: float = 0.0, acc_offset_v: float = 0.0, dp_offset_v: float = 0.0,
                      valve_v_per_v: float = 1.0, valve_offset_v: float = 0.0,
                      enable_line: str = "", hydraulics_line: str = "",
                      output_limit_v: float = 10.0) -> ChannelMap:
    """Validate the config's channel names and scales into a :class:`ChannelMap`.

    Every channel must be on ``device`` (``Dev1/ai0``), the three inputs must differ, the
    valve must be an AO channel and the inputs AI channels; the two digital lines must be
    port lines and must differ.
    """
    def check(name: str, value: str, kind: str) -> str:
        dev, _, chan = value.partition("/")
        if dev != device or not chan:
            raise DriverOpenError(f"daq {name} = {value!r}: expected '{device}/<{kind}N>'")
        if not chan.startswith(kind):
            raise DriverOpenError(f"daq {name} = {value!r} is not an {kind.upper()} channel")
        return value

    ins = [check("disp_channel", disp_channel, "ai"), check("acc_channel", acc_channel, "ai"),
           check("dp_channel", dp_channel, "ai")]
    if len(set(ins)) != 3:
        raise DriverOpenError(f"daq inputs must be three different channels, got {ins}")
    if enable_line:
        check("enable_line", enable_line, "port")
    if hydraulics_line:
        check("hydraulics_line", hydraulics_line, "port")
        if hydraulics_line == enable_line:
            raise DriverOpenError(f"daq hydraulics_line and enable_line must be different lines, "
                                  f"both are {hydraulics_line!r}")
    return ChannelMap(check("valve_channel", valve_channel, "ao"), *ins,
                      LinearScale(disp_m_per_v, disp_offset_v), LinearScale(acc_m_s2_per_v, acc_offset_v),
                      LinearScale(dp_pa_per_v, dp_offset_v), LinearScale(valve_v_per_v, valve_offset_v),
                      enable_line, hydraulics_line, float(output_limit_v))


def _import_nidaqmx():
    try:
        import nidaqmx  # noqa: F401  (vendor library: only on a rig PC)
        import nidaqmx.constants
        import nidaqmx.stream_readers
        import nidaqmx.stream_writers
    except ImportError as exc:
        raise DriverOpenError("the DAQ backend needs NI-DAQmx: `pip install .[daq]` for the Python "
                              f"package and NI's DAQmx runtime on the PC ({exc})") from None
    return nidaqmx


class DaqDriver(Driver):
    """NI-DAQmx analog rig; see the module docstring.  Keyword arguments = ``[driver.daq]``;
    ``rig`` (default drivers/rig.toml) gives the sensor scaling, the command limit and the
    valve amplifier's input range."""

    paces_loop = True
    lockstep = False

    def __init__(self, rate_hz: float = 1000.0, device: str = "Dev1", valve_channel: str = "Dev1/ao0",
                 disp_channel: str = "Dev1/ai0", acc_channel: str = "Dev1/ai1", dp_channel: str = "Dev1/ai2",
                 terminal_config: str = "differential", valve_v_per_v: float = 1.0,
                 valve_offset_v: float = 0.0, enable_line: str = "", hydraulics_line: str = "",
                 hold_setpoint_v: float = 0.0, rig: Rig | None = None):
        self.rig = rig = rig or default_rig()
        super().__init__(rate_hz, rig.valve.command_limit_v)
        if terminal_config not in TERMINAL_CONFIGS:
            raise DriverOpenError(f"daq terminal_config must be one of {TERMINAL_CONFIGS}, got {terminal_config!r}")
        sn = rig.sensors
        if not 0 < sn.full_scale_v <= CARD_MAX_INPUT_V:
            raise DriverOpenError(f"daq: the rig's sensors.full_scale_v ({sn.full_scale_v:g} V) is beyond "
                                  f"the card's +/-{CARD_MAX_INPUT_V:g} V input range")
        self.device = device
        self.terminal_config = terminal_config
        self.input_range_v = sn.full_scale_v
        self.hold_setpoint_v = self._checked_hold_setpoint(hold_setpoint_v)
        self.channels = build_channel_map(device, valve_channel, disp_channel, acc_channel, dp_channel,
                                          sn.lvdt_m_per_v, sn.accel_m_s2_per_v, sn.dp_pa_per_v,
                                          sn.lvdt_offset_v, sn.accel_offset_v, sn.dp_offset_v,
                                          valve_v_per_v, valve_offset_v, enable_line, hydraulics_line,
                                          rig.valve.full_scale_v)
        self._ai = self._ao = self._do = self._hyd = None
        self._seq = 0
        self._late = 0
        self._buf = None

    def _open(self) -> None:
        nidaqmx = _import_nidaqmx()
        c = nidaqmx.constants
        term = next((getattr(c.TerminalConfiguration, n) for n in _TERMINAL_NAMES[self.terminal_config]
                     if hasattr(c.TerminalConfiguration, n)), None)
        try:
            import numpy as np

            ai = nidaqmx.Task("shaketable-ai")
            for ch in self.channels.ai_channels:
                ai.ai_channels.add_ai_voltage_chan(ch, terminal_config=term, min_val=-self.input_range_v,
                                                   max_val=self.input_range_v)
            ai.timing.cfg_samp_clk_timing(self.rate_hz, sample_mode=c.AcquisitionType.HW_TIMED_SINGLE_POINT)
            ao = nidaqmx.Task("shaketable-ao")
            lim = self.channels.output_limit_v
            ao.ao_channels.add_ao_voltage_chan(self.channels.valve, min_val=-lim, max_val=lim)
            ao.timing.cfg_samp_clk_timing(self.rate_hz, source=f"/{self.device}/ai/SampleClock",
                                          sample_mode=c.AcquisitionType.HW_TIMED_SINGLE_POINT)
            self._ai, self._ao = ai, ao
            if self.channels.enable_line:
                self._do = nidaqmx.Task("shaketable-enable")
                self._do.do_channels.add_do_chan(self.channels.enable_line)
                self._do.write(False)
            if self.channels.hydraulics_line:
                self._hyd = nidaqmx.Task("shaketable-hydraulics")
                self._hyd.do_channels.add_do_chan(self.channels.hydraulics_line)
                self._hyd.write(self.hydraulics == "on")
            self._reader = nidaqmx.stream_readers.AnalogMultiChannelReader(ai.in_stream)
            self._writer = nidaqmx.stream_writers.AnalogSingleChannelWriter(ao.out_stream)
            self._buf = np.zeros(3)
            self._writer.write_one_sample(self.channels.command_to_volts(self.hold_setpoint_v))
            ao.start()  # the slave first, so it sees the master clock's first edge
            ai.start()
        except DriverOpenError:
            raise
        except Exception as exc:  # nidaqmx.DaqError, DaqNotFoundError (no runtime), ...
            self._close()
            raise DriverOpenError(f"NI-DAQmx: cannot set up {self.device}: {exc}") from exc
        self._seq = 0

    def _close(self) -> None:
        for name in ("_hyd", "_do", "_ao", "_ai"):
            task = getattr(self, name)
            if task is None:
                continue
            try:
                if name == "_ao":
                    self._writer.write_one_sample(self.channels.command_to_volts(self.hold_setpoint_v))
                if name in ("_do", "_hyd"):
                    task.write(False)
                task.close()
            except Exception:
                pass
            setattr(self, name, None)

    def _read(self, timeout_s: float | None) -> Sample:
        timeout = 2.0 / self.rate_hz if timeout_s is None else timeout_s
        try:
            if self._ai.wait_for_next_sample_clock(timeout=timeout):
                self._late += 1  # the loop missed a clock: counted, the sample is still this clock's
            self._reader.read_one_sample(self._buf, timeout=0.0)
        except Exception as exc:
            msg = str(exc)
            if "timeout" in msg.lower():
                raise DriverTimeout(f"NI-DAQmx: no sample clock within {timeout * 1e3:.1f} ms") from exc
            raise DriverIOError(f"NI-DAQmx read failed: {msg}") from exc
        d, a, p = self.channels.samples_to_si(self._buf)
        s = Sample(self._seq / self.rate_hz, d, a, p, Valid.ALL, self._seq)
        self._seq += 1
        return s

    def _write(self, valve_cmd_v: float) -> None:
        v = valve_cmd_v if self.mode is ValveMode.ACTIVE else self.hold_setpoint_v
        try:
            self._writer.write_one_sample(self.channels.command_to_volts(v), timeout=1.0 / self.rate_hz)
        except Exception as exc:
            raise DriverIOError(f"NI-DAQmx write failed: {exc}") from exc

    def _set_mode(self, mode: ValveMode) -> None:
        if mode is not ValveMode.ACTIVE:
            self._writer.write_one_sample(self.channels.command_to_volts(self.hold_setpoint_v))
        if self._do is not None:
            self._do.write(mode is not ValveMode.DISABLED)

    def _set_hydraulics(self, on: bool) -> None:
        if self._hyd is None:
            super()._set_hydraulics(on)  # no line configured: switching off refuses
            return
        try:
            self._hyd.write(on)
        except Exception as exc:
            raise DriverIOError(f"NI-DAQmx hydraulics line {self.channels.hydraulics_line}: {exc}") from exc

    def _health(self) -> dict:
        return {"backend": "daq", "device": self.device, "late_clocks": self._late, "samples": self._seq}
