"""NI-DAQ driver: scaling and channel mapping (pure functions), and the clear error when NI's
library is absent.  The hardware path itself is untested: there is no card or runtime here."""

from __future__ import annotations

from conftest import REPO_ROOT
import dataclasses
import importlib.util
import inspect

import pytest

from drivers import DriverOpenError, get_driver_class
from drivers.daq import DaqDriver, LinearScale, build_channel_map
from drivers.rig import load_rig

RIG = load_rig()

ARGS = dict(device="Dev1", valve_channel="Dev1/ao0", disp_channel="Dev1/ai0", acc_channel="Dev1/ai1",
            dp_channel="Dev1/ai2", disp_m_per_v=0.025, acc_m_s2_per_v=3.92266, dp_pa_per_v=2.1e6)


def test_linear_scale_round_trip_with_calibration():
    s = LinearScale(per_v=0.025, offset_v=0.12)
    assert s.to_si(0.12) == 0.0
    assert s.to_si(10.12) == pytest.approx(0.25)
    assert s.to_volts(s.to_si(3.3)) == pytest.approx(3.3)
    for bad in (0.0, float("nan"), float("inf")):
        with pytest.raises(DriverOpenError):
            LinearScale(per_v=bad)


def test_channel_map_orders_and_scales_the_inputs():
    m = build_channel_map(**ARGS, disp_offset_v=0.1, dp_offset_v=-0.05)
    assert m.ai_channels == ("Dev1/ai0", "Dev1/ai1", "Dev1/ai2")
    d, a, p = m.samples_to_si([4.1, -2.5, 0.95])
    assert d == pytest.approx(0.1) and a == pytest.approx(-9.80665) and p == pytest.approx(2.1e6)


def test_valve_command_scaling_and_clamp():
    m = build_channel_map(**ARGS, valve_v_per_v=0.5, valve_offset_v=0.2)   # amplifier gain 2, offset 0.2 V
    assert m.command_to_volts(1.0) == pytest.approx(2.2)
    assert m.command_to_volts(9.0) == 10.0 and m.command_to_volts(-9.0) == -10.0


@pytest.mark.parametrize("change,match", [
    ({"disp_channel": "Dev2/ai0"}, "expected 'Dev1/<aiN>'"),
    ({"acc_channel": "Dev1/ai0"}, "three different channels"),
    ({"valve_channel": "Dev1/ai3"}, "not an AO channel"),
    ({"dp_channel": "Dev1/ao1"}, "not an AI channel"),
    ({"dp_channel": "Dev1"}, "expected"),
])
def test_channel_map_rejects_bad_names(change, match):
    with pytest.raises(DriverOpenError, match=match):
        build_channel_map(**{**ARGS, **change})


def test_constructor_checks_and_registry():
    assert get_driver_class("daq") is DaqDriver
    d = DaqDriver(enable_line="Dev1/port0/line0")
    assert d.paces_loop and not d.lockstep and not d.is_open
    with pytest.raises(DriverOpenError, match="terminal_config"):
        DaqDriver(terminal_config="diff")
    wide = dataclasses.replace(RIG, sensors=dataclasses.replace(RIG.sensors, full_scale_v=20.0))
    with pytest.raises(DriverOpenError, match="sensors.full_scale_v"):
        DaqDriver(rig=wide)


def test_shipped_rig_config_keys_are_constructor_arguments():
    import tomllib

    cfg = tomllib.loads((REPO_ROOT / "deploy" / "config" / "rig-daq.toml").read_text())
    keys = set(cfg["driver"]["daq"])
    assert keys <= set(inspect.signature(DaqDriver).parameters), keys - set(inspect.signature(DaqDriver).parameters)
    DaqDriver(**cfg["driver"]["daq"])


@pytest.mark.skipif(importlib.util.find_spec("nidaqmx") is not None, reason="nidaqmx is installed here")
def test_open_without_nidaqmx_is_a_clear_open_error():
    d = DaqDriver()
    with pytest.raises(DriverOpenError, match=r"needs NI-DAQmx.*pip install \.\[daq\]"):
        d.open()
    assert not d.is_open


# -- the driver's calls into nidaqmx, against a stand-in for NI's library -----------------------
# The stand-in sits exactly where NI's runtime would (drivers.daq._import_nidaqmx): it records
# what the driver asks of each task.  Whether a real card does the same is untested here.
class _FakeTask:
    def __init__(self, lib, name):
        self.lib, self.name, self.channels, self.writes = lib, name, [], []
        self.ai_channels = self.ao_channels = self.do_channels = self
        self.timing = self
        self.in_stream = self.out_stream = self
        self.started = self.closed = False
        lib.tasks[name] = self

    # channel and timing set-up
    def add_ai_voltage_chan(self, ch, **kw):
        self.channels.append((ch, kw))

    add_ao_voltage_chan = add_ai_voltage_chan

    def add_do_chan(self, ch, **kw):
        self.channels.append((ch, kw))

    def cfg_samp_clk_timing(self, rate, **kw):
        self.rate = rate

    def start(self):
        self.started = True

    def close(self):
        self.closed = True

    def write(self, value):               # a DO task's static write
        self.writes.append(value)

    def wait_for_next_sample_clock(self, timeout):
        return False


class _FakeNidaqmx:
    def __init__(self, ai_volts):
        import types

        self.tasks: dict[str, _FakeTask] = {}
        self.ao_volts: list[float] = []
        lib = self
        self.constants = types.SimpleNamespace(
            TerminalConfiguration=types.SimpleNamespace(DIFF="diff", RSE="rse", NRSE="nrse",
                                                        PSEUDO_DIFF="pdiff", DEFAULT="default"),
            AcquisitionType=types.SimpleNamespace(HW_TIMED_SINGLE_POINT="hwtsp"))

        class Reader:
            def __init__(self, stream):
                pass

            def read_one_sample(self, buf, timeout):
                buf[:] = ai_volts

        class Writer:
            def __init__(self, stream):
                pass

            def write_one_sample(self, v, timeout=None):
                lib.ao_volts.append(v)

        self.stream_readers = types.SimpleNamespace(AnalogMultiChannelReader=Reader)
        self.stream_writers = types.SimpleNamespace(AnalogSingleChannelWriter=Writer)

    def Task(self, name):
        return _FakeTask(self, name)


@pytest.fixture
def fake_ni(monkeypatch):
    def install(ai_volts):
        lib = _FakeNidaqmx(ai_volts)
        monkeypatch.setattr("drivers.daq._import_nidaqmx", lambda: lib)
        return lib
    return install


def test_hydraulics_line_follows_the_interlock(fake_ni):
    lib = fake_ni([0.0, 0.0, 0.0])
    d = DaqDriver(enable_line="Dev1/port0/line0", hydraulics_line="Dev1/port0/line1")
    d.open()
    hyd, enable = lib.tasks["shaketable-hydraulics"], lib.tasks["shaketable-enable"]
    assert hyd.channels[0][0] == "Dev1/port0/line1" and enable.channels[0][0] == "Dev1/port0/line0"
    assert hyd.writes == [True]                # supply on while the service supervises
    d.enable()
    d.set_hydraulics(False)                    # the interlock's output
    assert hyd.writes == [True, False] and enable.writes == [False, True]
    assert d.health()["hydraulics"] == "off"
    d.set_hydraulics(True)                     # operator reset
    assert hyd.writes[-1] is True and d.health()["hydraulics"] == "on"
    d.close()
    assert hyd.writes[-1] is False and hyd.closed   # no supervision, no supply


def test_without_a_hydraulics_line_switching_off_is_refused(fake_ni):
    from drivers import DriverIOError

    fake_ni([0.0, 0.0, 0.0])
    d = DaqDriver(enable_line="Dev1/port0/line0")
    d.open()
    with pytest.raises(DriverIOError, match="no hydraulics-off output"):
        d.set_hydraulics(False)
    d.close()
    with pytest.raises(DriverOpenError, match="different lines"):
        DaqDriver(enable_line="Dev1/port0/line0", hydraulics_line="Dev1/port0/line0")


def test_the_rig_description_scales_the_channels(fake_ni):
    """Sensor ranges and zero offsets from the rig file reach the AI scaling; the valve
    amplifier's full scale is the AO range; the command limit clamps the written command."""
    rig = dataclasses.replace(
        RIG, sensors=dataclasses.replace(RIG.sensors, lvdt_range_m=0.2, lvdt_offset_v=0.5,
                                         accel_offset_v=-0.1),
        valve=dataclasses.replace(RIG.valve, full_scale_v=8.0, command_limit_v=6.0))
    lib = fake_ni([2.5, 0.9, -5.0])
    d = DaqDriver(rig=rig)
    d.open()
    ai, ao = lib.tasks["shaketable-ai"], lib.tasks["shaketable-ao"]
    assert [c for c, _ in ai.channels] == ["Dev1/ai0", "Dev1/ai1", "Dev1/ai2"]
    assert all(kw["max_val"] == RIG.sensors.full_scale_v for _, kw in ai.channels)
    assert ao.channels[0][1] == {"min_val": -8.0, "max_val": 8.0}
    s = d.read()
    assert s.disp_m == pytest.approx((2.5 - 0.5) * 0.2 / 10.0)
    assert s.acc_m_s2 == pytest.approx((0.9 + 0.1) * RIG.sensors.accel_range_m_s2 / 10.0)
    assert s.dp_pa == pytest.approx(-5.0 * RIG.sensors.dp_range_pa / 10.0)
    d.enable()
    d.write(9.0)
    assert lib.ao_volts[-1] == 6.0             # clamped to the rig's command limit
    d.close()
