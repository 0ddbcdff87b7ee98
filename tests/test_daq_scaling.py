"""NI-DAQ driver: scaling and channel mapping (pure functions), and the clear error when NI's
library is absent.  The hardware path itself is untested: there is no card or runtime here."""

from __future__ import annotations

import dataclasses
import importlib.util
import inspect
from pathlib import Path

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

    cfg = tomllib.loads((Path(__file__).parents[1] / "deploy" / "config" / "rig-daq.toml").read_text())
    keys = set(cfg["driver"]["daq"])
    assert keys <= set(inspect.signature(DaqDriver).parameters), keys - set(inspect.signature(DaqDriver).parameters)
    DaqDriver(**cfg["driver"]["daq"])


@pytest.mark.skipif(importlib.util.find_spec("nidaqmx") is not None, reason="nidaqmx is installed here")
def test_open_without_nidaqmx_is_a_clear_open_error():
    d = DaqDriver()
    with pytest.raises(DriverOpenError, match=r"needs NI-DAQmx.*pip install \.\[daq\]"):
        d.open()
    assert not d.is_open
