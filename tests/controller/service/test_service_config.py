"""Service configuration: every error names its key; defaults and units are documented."""

from __future__ import annotations

from conftest import REPO_ROOT
import dataclasses

import pytest

from controller.service import config as C

REPO = REPO_ROOT


def error_for(data: dict) -> C.ConfigError:
    with pytest.raises(C.ConfigError) as info:
        C.parse_config(data)
    return info.value


def test_defaults_are_valid_and_frozen():
    cfg = C.parse_config({})
    assert cfg.loop.rate_hz == 1000 and cfg.loop.clock == "timer"
    assert cfg.operator.command_endpoint == "tcp://127.0.0.1:5555"
    assert cfg.operator.telemetry_endpoint == "tcp://127.0.0.1:5556"
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.loop.rate_hz = 2000  # type: ignore[misc]
    with pytest.raises(TypeError):
        cfg.driver.can["x"] = 1  # type: ignore[index]


@pytest.mark.parametrize("data, key, words", [
    ({"loop": {"rate_hz": 500}}, "loop.rate_hz", "must be one of 1000, 2000, 4000"),
    ({"loop": {"rate_hz": 1000.0}}, "loop.rate_hz", "must be an integer"),
    ({"loop": {"rate_hz": "1000"}}, "loop.rate_hz", "must be an integer"),
    ({"loop": {"clock": "wallclock"}}, "loop.clock", "must be one of timer, driver, lockstep"),
    ({"loop": {"sched_fifo_priority": 100}}, "loop.sched_fifo_priority", "must be <= 99"),
    ({"loop": {"mlockall": 1}}, "loop.mlockall", "must be true or false"),
    ({"loop": {"cpu_affinity": [0, "1"]}}, "loop.cpu_affinity", "list of CPU numbers"),
    ({"loop": {"max_consecutive_overruns": 0}}, "loop.max_consecutive_overruns", "must be >= 1"),
    ({"loop": {"spin_us": 1500.0}}, "loop.spin_us", "must be <= 1000"),
    ({"loop": {"rate_hz": 4000, "spin_us": 300.0}}, "loop.spin_us", "shorter than the period"),
    ({"loop": {"clock": "lockstep", "sched_fifo_priority": 50}}, "loop.sched_fifo_priority",
     "must be 0"),
    ({"loop": {"ratehz": 1000}}, "loop.ratehz", "unknown key"),
    ({"looop": {}}, "looop", "unknown section"),
    ({"loop": 3}, "loop", "must be a table"),
    ({"driver": {"backend": "serial"}}, "driver.backend", "must be one of sim, can, daq"),
    ({"driver": {"sim": {"mass_kg": 1.0}}}, "driver.sim.mass_kg", "unknown key"),
    ({"driver": {"sim": {"specimen_mass_kg": -1.0}}}, "driver.sim.specimen_mass_kg", "must be >= 0"),
    ({"driver": {"can": "can0"}}, "driver.can", "must be a table"),
    ({"controller": {"kind": "pid"}}, "controller.kind", "must be one of"),
    ({"safety": {"stop_ramp_s": 0.0}}, "safety.stop_ramp_s", "must be > 0"),
    ({"safety": {"stale_timeout_s": 0.001}}, "safety.stale_timeout_s", "must be >= 2 periods"),
    ({"safety": {"tracking_error_m_s2": float("nan")}}, "safety.tracking_error_m_s2", "finite"),
    ({"safety": {"interlock_action": "ignore"}}, "safety.interlock_action", "must be one of"),
    ({"recording": {"flush_interval_s": 5.0}}, "recording.flush_interval_s", "must be <= 1"),
    ({"operator": {"command_endpoint": "tcp://0.0.0.0:5555"}}, "operator.command_endpoint",
     "requires CURVE keys"),
    ({"operator": {"telemetry_endpoint": "tcp://192.168.1.2:5556"}}, "operator.telemetry_endpoint",
     "requires CURVE keys"),
    ({"operator": {"command_endpoint": "udp://127.0.0.1:5555"}}, "operator.command_endpoint",
     "must be tcp://HOST:PORT"),
    ({"operator": {"command_endpoint": "tcp://127.0.0.1:99999"}}, "operator.command_endpoint",
     "port must be"),
    ({"operator": {"telemetry_rate_hz": 10.0}}, "operator.telemetry_rate_hz", "must be >= 50"),
    ({"operator": {"telemetry_rate_hz": 200.0}}, "operator.telemetry_rate_hz", "must be <= 100"),
    ({"operator": {"telemetry_endpoint": "tcp://127.0.0.1:5555"}}, "operator.telemetry_endpoint",
     "must differ"),
    ({"logging": {"format": "xml"}}, "logging.format", "must be one of json, console"),
])
def test_errors_name_the_key(data, key, words):
    err = error_for(data)
    assert err.key == key
    assert str(err).startswith(f"{key}: ")
    assert words in str(err)


def test_load_config_names_file_and_key(tmp_path):
    p = tmp_path / "svc.toml"
    p.write_text("[loop]\nrate_hz = 1500\n")
    with pytest.raises(C.ConfigError) as info:
        C.load_config(p)
    assert info.value.key == "loop.rate_hz"
    assert str(p) in str(info.value)
    p.write_text("[loop\n")
    with pytest.raises(C.ConfigError, match="not valid TOML"):
        C.load_config(p)
    with pytest.raises(C.ConfigError, match="no such configuration file"):
        C.load_config(tmp_path / "missing.toml")


def test_backend_tables_pass_through_untouched():
    cfg = C.parse_config({"driver": {"backend": "can", "can": {"channel": "vcan0", "node_ids": [1, 2]}},
                          "rig": {"path": "rig.toml"}})
    assert dict(cfg.driver.can) == {"channel": "vcan0", "node_ids": [1, 2]}


def test_effective_config_round_trips():
    cfg = C.parse_config({"loop": {"rate_hz": 2000, "cpu_affinity": [1]},
                          "driver": {"sim": {"seed": 7}}, "safety": {"stroke_m": 0.2}})
    again = C.parse_config(C.to_dict(cfg))
    assert again == cfg
    assert '"rate_hz": 2000' in C.to_json(cfg)
    assert cfg.replace(loop={"clock": "lockstep"}).loop.clock == "lockstep"
    with pytest.raises(C.ConfigError, match="loop.rate_hz"):
        cfg.replace(loop={"rate_hz": 3})


def _leaf_fields(cls, prefix):
    for f in dataclasses.fields(cls):
        if f.name == "origin":
            continue
        fac = f.default_factory
        if fac is not dataclasses.MISSING and dataclasses.is_dataclass(fac):
            yield from _leaf_fields(fac, f"{prefix}.{f.name}")
        else:
            yield f"{prefix}.{f.name}", f


def test_every_key_has_unit_doc_and_appears_in_the_reference_table():
    table = C.reference_markdown()
    n = 0
    for section, cls in C._SECTIONS.items():
        for key, f in _leaf_fields(cls, section):
            assert "unit" in f.metadata and f.metadata.get("doc"), key
            assert f"| `{key}` |" in table, key
            n += 1
    assert n >= 45
    # a unit column is filled where the key carries one in its name
    assert "| `loop.rate_hz` | `1000` | Hz |" in table
    assert "| `safety.stroke_margin_m` | `0.02` | m |" in table


# deploy/config/rig.toml is the rig description the configs name (drivers/rig.py), not a config.
EXAMPLES = sorted(p for p in (REPO / "deploy" / "config").glob("*.toml") if p.name != "rig.toml")


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_example_configs_load(path):
    cfg = C.load_config(path)
    assert cfg.origin == str(path)


def test_a_sim_lockstep_example_exists():
    clocks = {C.load_config(p).loop.clock for p in EXAMPLES}
    assert "lockstep" in clocks


def test_backend_options_are_checked_against_the_driver_at_start():
    from controller.service.core import build_driver
    from plant_sim.params import load_plant_params

    plant = load_plant_params()
    cfg = C.parse_config({"driver": {"backend": "can", "can": {"channel": "vcan9", "bogus": 1}},
                          "loop": {"clock": "lockstep"}})
    with pytest.raises(C.ConfigError) as info:
        build_driver(cfg, plant, 0.0)
    assert info.value.key == "driver.can.bogus" and "accepted:" in str(info.value)
    ok = C.parse_config({"driver": {"backend": "can", "can": {"channel": "vcan9"}},
                         "loop": {"rate_hz": 2000, "clock": "lockstep"}})
    drv = build_driver(ok, plant, 0.0)
    assert drv.rate_hz == 2000 and not drv.is_open


def test_non_loopback_endpoint_is_accepted_with_curve_keys():
    """A console on another PC is allowed once CURVE is configured (the bind is then authenticated)."""
    cfg = C.parse_config({"operator": {"command_endpoint": "tcp://0.0.0.0:5555",
                                     "curve_secret_key_path": "/etc/shaketable/server.key_secret",
                                     "curve_authorized_dir": "/etc/shaketable/clients"}})
    assert cfg.operator.command_endpoint == "tcp://0.0.0.0:5555"
