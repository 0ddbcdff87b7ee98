"""The rig description: one file, read in one place, and what reads it.

The shipped drivers/rig.toml describes the table plant_sim/params.toml simulates, so the
offline results see no mismatch; the tests below also give the service a rig file that
deliberately differs from the simulated plant and check that the rig's numbers, not the
plant's, set the limits, the feasibility check and the controller design.
"""

from __future__ import annotations

from conftest import REPO_ROOT
import dataclasses
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from controller.service import config as C
from drivers.rig import DEFAULT_RIG_PATH, RigError, load_rig, parse_rig
from plant_sim.model import D_T
from plant_sim.params import load_plant_params

REPO = REPO_ROOT
RIG_DATA = tomllib.loads(DEFAULT_RIG_PATH.read_text())


def rig_file(tmp_path: Path, **sections) -> Path:
    """A copy of the shipped rig file with some keys changed."""
    data = {k: dict(v) for k, v in RIG_DATA.items()}
    for name, values in sections.items():
        data[name].update(values)
    lines = []
    for name, sec in data.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {v!r}" if not isinstance(v, str) else f'{k} = "{v}"' for k, v in sec.items()]
    p = tmp_path / "rig.toml"
    p.write_text("\n".join(lines).replace("True", "true").replace("False", "false") + "\n")
    return p


def test_the_shipped_rig_describes_the_simulated_table():
    rig, plant = load_rig(), load_plant_params()
    assert rig.origin == str(DEFAULT_RIG_PATH)
    for name in ("mass_kg", "stroke_m", "centring_stiffness_n_m", "velocity_limit_m_s", "force_limit_n"):
        assert getattr(rig.table, name) == getattr(plant.table, name), name
    assert rig.hydraulics.piston_area_m2 == plant.hydraulics.piston_area_m2
    assert rig.hydraulics.supply_pressure_pa == plant.hydraulics.supply_pressure_pa
    for name in ("full_scale_v", "lvdt_range_m", "accel_range_m_s2", "dp_range_pa"):
        assert getattr(rig.sensors, name) == getattr(plant.sensors, name), name
    assert rig.valve.full_scale_v == plant.valve.spool_limit_v
    assert rig.valve.eds_path.is_file()
    assert rig.sensors.lvdt_m_per_v == pytest.approx(0.025)      # 25 mm/V
    assert rig.sensors.accel_m_s2_per_v == pytest.approx(3.92266)  # 2.5 V/g


@pytest.mark.parametrize("change,message", [
    ({"table": {"stroke_m": -0.1}}, r"table\.stroke_m must be > 0"),
    ({"table": {"stroke_m": "wide"}}, r"table\.stroke_m must be a number"),
    ({"valve": {"command_limit_v": 12.0}}, r"valve\.command_limit_v \(12 V\) must not exceed valve\.full_scale_v"),
    ({"valve": {"product_code": 1.5}}, r"valve\.product_code must be an integer"),
    ({"valve": {"eds": "nosuch.eds"}}, r"valve\.eds = 'nosuch\.eds' is not a file"),
    ({"sensors": {"lvdt_offset_v": 10.0}}, r"sensors\.lvdt_offset_v must lie inside"),
    ({"table": {"force_limit_n": 300e3}}, r"table\.force_limit_n .* exceeds what the actuator can give"),
    ({"table": {"bogus_m": 1.0}}, r"\[table\] unknown key\(s\) \['bogus_m'\]"),
])
def test_a_bad_rig_file_names_the_key(tmp_path, change, message):
    p = rig_file(tmp_path, **change)
    with pytest.raises(RigError, match=message) as info:
        load_rig(p)
    assert str(p) in str(info.value) and "\n" not in str(info.value)


def test_missing_key_section_and_file(tmp_path):
    data = {k: dict(v) for k, v in RIG_DATA.items()}
    del data["sensors"]["dp_range_pa"]
    with pytest.raises(RigError, match=r"sensors\.dp_range_pa is missing"):
        parse_rig(data)
    with pytest.raises(RigError, match=r"missing section \[valve\]"):
        parse_rig({k: v for k, v in RIG_DATA.items() if k != "valve"})
    with pytest.raises(RigError, match="cannot read the rig file"):
        load_rig(tmp_path / "absent.toml")


# -- the service configuration -----------------------------------------------------------------
@pytest.mark.parametrize("backend,clock", [("can", "timer"), ("can", "driver"), ("daq", "driver")])
def test_a_real_rig_config_without_a_rig_file_is_refused(backend, clock):
    with pytest.raises(C.ConfigError) as info:
        C.parse_config({"driver": {"backend": backend}, "loop": {"clock": clock}})
    assert info.value.key == "rig.path" and f'driver.backend = "{backend}"' in str(info.value)


def test_simulated_plants_may_use_the_shipped_rig():
    assert C.parse_config({"driver": {"backend": "can"}, "loop": {"clock": "lockstep"}}).rig.path == ""
    assert C.parse_config({}).rig.path == ""


def test_serve_refuses_at_start_with_one_line(tmp_path, capsys):
    from controller import cli

    cfg = tmp_path / "rig.toml"
    cfg.write_text('[loop]\nclock = "driver"\n[driver]\nbackend = "daq"\n')
    assert cli.main(["serve", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("shaketable serve: error: rig.path:")


def test_rig_path_is_relative_to_the_config_file(tmp_path):
    from controller.service.core import load_service_rig

    etc = tmp_path / "etc"
    etc.mkdir()
    rig_file(etc, table={"stroke_m": 0.2})
    cfg_path = etc / "controller.toml"
    cfg_path.write_text('[driver]\nbackend = "daq"\n[loop]\nclock = "driver"\n[rig]\npath = "rig.toml"\n')
    cfg = C.load_config(cfg_path)
    assert load_service_rig(cfg).table.stroke_m == 0.2
    broken = C.parse_config({"rig": {"path": str(tmp_path / "none.toml")}})
    with pytest.raises(C.ConfigError) as info:
        load_service_rig(broken)
    assert info.value.key == "rig.path" and "cannot read the rig file" in str(info.value)


def test_shipped_real_rig_configs_name_a_rig_file():
    configs = [p for p in (REPO / "deploy" / "config").glob("*.toml") if p.name != "rig.toml"]
    assert len(configs) >= 5
    for path in configs:
        assert C.load_config(path).rig.path == "rig.toml", path.name
    assert (REPO / "deploy" / "config" / "rig.toml").resolve() == DEFAULT_RIG_PATH.resolve()
    # The sensor ranges are no longer repeated in the driver tables.
    for name in ("rig-can0.toml", "rig-daq.toml"):
        text = (REPO / "deploy" / "config" / name).read_text()
        assert not re.search(r"^(disp_limit_m|acc_limit_m_s2|dp_limit_pa|disp_m_per_v|input_range_v)\s*=",
                             text, re.M)


# -- a deliberate mismatch between the rig file and the simulated plant ------------------------
#: The rig file says the table is short-stroked (0.06 m), slower and heavier than the
#: simulated plant (0.25 m, 1.5 m/s, 6000 kg).
MISMATCH = {"table": {"stroke_m": 0.06, "velocity_limit_m_s": 0.8, "mass_kg": 7000.0}}


def short_stroke_motion() -> list[float]:
    """0.6 m/s^2 at 0.5 Hz, ramped over 12 s: 61 mm of displacement, which the simulated
    0.25 m table follows and the rig file's 0.06 m stroke does not allow."""
    t = np.arange(12000) / 1000.0
    return (0.6 * np.sin(np.pi * t) * np.sin(np.pi * t / 12.0) ** 2).tolist()


def assert_stroke_interlock_at_the_rigs_stroke(core) -> None:
    core.handle("load", {"desired_acc_m_s2": short_stroke_motion()})
    core.handle("arm")
    n0 = core.runs_completed
    core.handle("start")
    result = core.wait_run_finished(n0, timeout_s=180)
    assert result["end_reason"] == "interlock:stroke", result["end_reason"]
    trip = result["trips"][0]
    # tripped at the rig's stop-within (0.06 - 0.02 m), far inside the plant's 0.25 m
    assert 0.04 < abs(trip["values"]["predicted_stop_m"]) and abs(trip["values"]["disp_m"]) < 0.06


def test_a_rig_that_differs_from_the_plant_is_honoured(tmp_path):
    """The service's limits, its feasibility check and its controller design follow the rig
    file; the in-process plant keeps its own truth, and the stroke interlock trips at the
    rig's stroke on a motion the plant could follow."""
    from controller.api import build_controller
    from controller.controllers import reference_model
    from controller.service.core import CommandError, ServiceCore

    path = rig_file(tmp_path, **MISMATCH)
    base = {"loop": {"clock": "lockstep"}, "rig": {"path": str(path)},
            "recording": {"dir": str(tmp_path / "runs"), "post_trip_s": 0.2}}
    core = ServiceCore(C.parse_config(base), isolation="thread").start()
    try:
        assert core.limits.stroke_m == 0.06 and core.limits.velocity_limit_m_s == 0.8
        assert core.driver.plant.params.table.stroke_m == 0.25         # the plant's truth
        # nacc1 needs 98 mm of stroke: within 90 % of the plant's 0.25 m, beyond the rig's
        with pytest.raises(CommandError) as info:
            core.handle("load", {"record": "nacc1", "mass_kg": 0.0})
        assert info.value.code == "infeasible" and "table.stroke_m = 0.06" in info.value.message
    finally:
        core.close()
    nominal = ServiceCore(C.parse_config({**base, "rig": {"path": ""}})).start()
    try:
        nominal.handle("load", {"record": "nacc1", "mass_kg": 0.0})
    finally:
        nominal.close()

    # The controller design: the rig's table mass makes the MRAC reference model.
    rig = load_rig(path)
    ctrl = build_controller("mrac+tvc", 1e-3, rig=rig)
    m = ctrl.params.mrac
    heavy_am, _ = reference_model(rig, m.reference_centring_hz, m.reference_centring_damping)
    nominal_am, _ = reference_model(load_rig(), m.reference_centring_hz, m.reference_centring_damping)
    assert heavy_am[1, 2] == pytest.approx(nominal_am[1, 2] * 6000.0 / 7000.0)  # k_s / m_t
    assert not np.array_equal(ctrl._c, build_controller("mrac+tvc", 1e-3)._c)

    core = ServiceCore(C.parse_config({**base, "controller": {"check_feasibility": False}}),
                       isolation="thread").start()
    try:
        assert_stroke_interlock_at_the_rigs_stroke(core)
        assert abs(core.driver.plant.x[D_T]) < 0.06
    finally:
        core.close()


@pytest.mark.timeout(240)
def test_a_rig_that_differs_from_the_plant_is_honoured_over_can(tmp_path):
    """The same mismatch in HIL: the service is the CAN master of the plant simulator in its
    own process (which knows nothing of the rig file) and trips at the rig's stroke."""
    from controller.service.core import ServiceCore
    from drivers.can_transport import RemoteBusServerProcess
    from plant_sim.hil import HilProcess

    with RemoteBusServerProcess(channel="test-rig-mismatch") as srv, HilProcess(srv.url, seed=3):
        cfg = C.parse_config({"loop": {"clock": "lockstep"}, "rig": {"path": str(rig_file(tmp_path, **MISMATCH))},
                              "driver": {"backend": "can", "can": {"interface": "remote", "channel": srv.url,
                                                                   "lockstep": True}},
                              "controller": {"check_feasibility": False},
                              "recording": {"dir": str(tmp_path / "runs"), "post_trip_s": 0.2}})
        core = ServiceCore(cfg).start()
        try:
            assert core.limits.stroke_m == 0.06
            assert_stroke_interlock_at_the_rigs_stroke(core)
        finally:
            core.close()


def test_the_controller_may_not_command_beyond_the_rig(tmp_path):
    from controller.api import build_controller
    from controller.base import ControllerError

    narrow = load_rig(rig_file(tmp_path, valve={"command_limit_v": 8.0}))
    with pytest.raises(ControllerError, match=r"exceeds the rig's valve\.command_limit_v \(8 V"):
        build_controller("tvc-paper", 1e-3, rig=narrow)
    assert build_controller("tvc-paper", 1e-3).command_limit_v == load_rig().valve.command_limit_v


def test_the_valve_scale_crosses_the_wire_as_described(tmp_path):
    """The master encodes percent with the rig's volts per 100 %; the simulated valve reads
    percent on its own scale (plant_sim: 10 V = 100 %).  A rig that says 8 V = 100 % sends
    4 V as 50 %, which the simulated valve runs as 5 V."""
    from drivers.sim import InProcessDriver

    rig = load_rig(rig_file(tmp_path, valve={"full_scale_v": 8.0, "command_limit_v": 8.0}))
    with InProcessDriver(rig=rig) as drv:
        drv.enable()
        drv.read()
        drv.write(4.0)
        drv.read()
        assert drv._active_v == 5.0
        drv.write(9.0)                      # clamped to the rig's 8 V: 100 %
        drv.read()
        assert drv._active_v == 10.0


@pytest.mark.parametrize("change,match", [({"product_code": 0x999}, r"product code 0x00000408, expected 0x00000999"),
                                          ({"vendor_id": 0x2A}, r"0x1018:1 vendor-ID 0x00000000, expected 0x0000002A")])
def test_the_can_master_checks_the_valve_the_rig_file_names(tmp_path, change, match):
    """The valve's identity in the rig file is checked against the node's 0x1018 at open
    (against the HIL simulator's valve node, whose identity is the shipped EDS's)."""
    from drivers import DriverOpenError
    from test_can_master import SimThread

    sim = SimThread()
    try:
        wrong = load_rig(rig_file(tmp_path, valve=change))
        drv = sim.driver(rig=wrong)
        with pytest.raises(DriverOpenError, match=match) as info:
            drv.open()
        assert "valve" in str(info.value) and "rig file" in str(info.value) and not drv.is_open
        right = sim.driver()
        right.open()
        assert right.health()["nodes"]["valve"]["product_code"] == load_rig().valve.product_code
        right.close()
    finally:
        sim.close()


def test_a_hold_setpoint_beyond_the_rig_command_limit_is_refused(tmp_path):
    from drivers import DriverOpenError
    from drivers.daq import DaqDriver
    from drivers.sim import InProcessDriver

    narrow = load_rig(rig_file(tmp_path, valve={"command_limit_v": 2.0}))
    for cls in (InProcessDriver, DaqDriver):
        with pytest.raises(DriverOpenError, match=r"hold_setpoint_v = 2.5 V is outside the command limit \+/-2 V"):
            cls(hold_setpoint_v=2.5, rig=narrow)
        assert cls(hold_setpoint_v=-2.0, rig=narrow).hold_setpoint_v == -2.0
