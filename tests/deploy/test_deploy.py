"""deploy/: every shipped config loads with its own loader, the systemd units carry the keys the
control PC needs and agree with the configs, and prepare-control-pc.sh --dry-run shows the
CAN steps without changing anything.

The script is only ever run with --dry-run here: without it, it changes the machine.
"""

from __future__ import annotations

from conftest import REPO_ROOT
import configparser
import inspect
import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

from controller.service import config as C
from plant_sim import hil

REPO = REPO_ROOT
DEPLOY = REPO / "deploy"
RIG_FILE = DEPLOY / "config" / "rig.toml"   # the rig description the configs name, not a config
SERVICE_CONFIGS = sorted(p for p in (DEPLOY / "config").glob("*.toml") if p != RIG_FILE)
PLANT_SIM_CONFIGS = sorted((DEPLOY / "plant-sim").glob("*.toml"))
UNITS = {"controller": DEPLOY / "systemd" / "shaketable-controller.service",
         "plant-sim": DEPLOY / "systemd" / "shaketable-plant-sim.service"}
SCRIPT = DEPLOY / "prepare-control-pc.sh"


def _kind(path: Path) -> str | None:
    """'service' or 'plant-sim' for a TOML whose top-level tables are one loader's; else None."""
    data = tomllib.loads(path.read_text())
    keys = set(data)
    if keys and keys <= set(C._SECTIONS):
        return "service"
    if keys & {"transport", "hil"} and keys <= {"transport", "plant", "hil", "faults"}:
        return "plant-sim"
    return None


def _shipped_tomls() -> list[Path]:
    """Every TOML file the repository tracks (or adds), outside virtualenvs and run output."""
    try:
        out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard",
                              "*.toml"], cwd=REPO, capture_output=True, text=True, check=True).stdout
        paths = [REPO / p for p in out.split()]
    except (OSError, subprocess.CalledProcessError):
        paths = [p for p in REPO.rglob("*.toml") if ".venv" not in p.parts]
    return sorted(p for p in paths if p.is_file() and "demo-out" not in p.parts)


# -- configs ----------------------------------------------------------------------------------
def test_the_three_setups_are_shipped():
    names = {p.name for p in SERVICE_CONFIGS}
    assert {"hil-vcan0.toml", "rig-can0.toml", "rig-daq.toml"} <= names
    assert "hil-vcan0.toml" in {p.name for p in PLANT_SIM_CONFIGS}


@pytest.mark.parametrize("path", SERVICE_CONFIGS, ids=lambda p: p.name)
def test_service_config_loads(path):
    assert _kind(path) == "service", f"{path.name} in deploy/config/ is not a service config"
    cfg = C.load_config(path)
    assert cfg.origin == str(path)
    # Deployed configs keep the operator sockets on loopback (the loader enforces it; this
    # pins that no example relies on a wildcard port a console could not find).
    assert cfg.operator.command_endpoint.startswith("tcp://127.0.0.1:")


@pytest.mark.parametrize("path", [p for p in SERVICE_CONFIGS if C.load_config(p).driver.backend == "can"],
                         ids=lambda p: p.name)
def test_can_configs_build_their_driver(path):
    """The [driver.can] table reaches CanOpenDriver's constructor unchanged: every key must be
    one it takes (the bus is not opened)."""
    from controller.service.core import build_driver
    from plant_sim.params import load_plant_params

    cfg = C.load_config(path)
    d = build_driver(cfg, load_plant_params(), 0.0)
    assert d.interface == "socketcan" and d.bitrate == 1_000_000
    assert not d.is_open


def test_daq_config_builds_its_driver():
    """The [driver.daq] keys are DaqDriver's (constructing it does not import nidaqmx), and
    the card paces the loop, so the example uses the `driver` clock."""
    from controller.service.core import build_driver
    from plant_sim.params import load_plant_params

    cfg = C.load_config(DEPLOY / "config" / "rig-daq.toml")
    assert cfg.driver.backend == "daq" and cfg.driver.daq
    from drivers import get_driver_class
    params = inspect.signature(get_driver_class("daq")).parameters
    assert set(cfg.driver.daq) <= set(params), set(cfg.driver.daq) - set(params)
    d = build_driver(cfg, load_plant_params(), 0.0)
    # What the service asks of a driver for clock = "driver": its read waits for the hardware.
    assert cfg.loop.clock == "driver" and d.paces_loop and not d.lockstep and not d.is_open


@pytest.mark.parametrize("path", PLANT_SIM_CONFIGS, ids=lambda p: p.name)
def test_plant_sim_config_loads(path):
    assert _kind(path) == "plant-sim"
    cfg = hil.load_config(path)
    assert cfg["hil"]["mode"] in hil.MODES and cfg["transport"]["channel"]


def test_hil_pair_agrees():
    """The HIL service and simulator configs must meet on one bus, rate and set of node ids."""
    svc = C.load_config(DEPLOY / "config" / "hil-vcan0.toml")
    sim = hil.load_config(DEPLOY / "plant-sim" / "hil-vcan0.toml")
    can = dict(svc.driver.can)
    assert (can["interface"], can["channel"]) == (sim["transport"]["interface"], sim["transport"]["channel"])
    assert float(svc.loop.rate_hz) == float(sim["plant"]["rate_hz"])
    assert bool(can.get("lockstep", False)) == (sim["hil"]["mode"] == "lockstep")
    for role in ("valve", "lvdt", "accel"):
        assert can[f"{role}_node_id"] == sim["hil"][f"{role}_node_id"]


def test_every_shipped_serve_or_plant_sim_config_loads():
    """Any TOML the project ships that is a serve or plant-sim config, wherever it lives."""
    seen = {"service": 0, "plant-sim": 0}
    for path in _shipped_tomls():
        kind = _kind(path)
        if kind == "service":
            C.load_config(path)
        elif kind == "plant-sim":
            hil.load_config(path)
        elif path == RIG_FILE:
            continue
        else:
            assert DEPLOY / "config" not in path.parents and DEPLOY / "plant-sim" not in path.parents, \
                f"{path} is in deploy/ but is neither a service nor a plant-sim config"
            continue
        seen[kind] += 1
    assert seen["service"] >= len(SERVICE_CONFIGS) and seen["plant-sim"] >= len(PLANT_SIM_CONFIGS)


# -- systemd units ----------------------------------------------------------------------------
def _unit(path: Path) -> configparser.ConfigParser:
    # systemd units are INI with repeatable keys (Environment=); strict=False keeps the last.
    p = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    p.optionxform = str  # keys are case-sensitive in systemd
    p.read_string(path.read_text(), source=str(path))
    return p


def _cpus(spec: str) -> set[int]:
    out: set[int] = set()
    for part in re.split(r"[\s,]+", spec.strip()):
        if "-" in part:
            a, b = part.split("-")
            out |= set(range(int(a), int(b) + 1))
        elif part:
            out.add(int(part))
    return out


@pytest.mark.parametrize("name", UNITS)
def test_unit_has_the_required_keys(name):
    u = _unit(UNITS[name])
    assert set(u.sections()) >= {"Unit", "Service", "Install"}
    unit, svc = u["Unit"], u["Service"]
    assert unit.get("Description")
    assert int(unit["StartLimitIntervalSec"]) > 0 and int(unit["StartLimitBurst"]) >= 1
    assert svc["User"] == "shaketable" and svc["Group"] == "shaketable"
    want = "serve --config /etc/shaketable/controller.toml" if name == "controller" \
        else "plant-sim --config /etc/shaketable/plant-sim.toml"
    assert want in svc["ExecStart"] and svc["ExecStart"].startswith("/opt/shaketable/.venv/bin/shaketable ")
    assert svc["Restart"] == "on-failure"
    assert svc["RestartPreventExitStatus"] == "2"   # a config error does not loop
    assert svc["KillSignal"] == "SIGTERM"           # the service's clean stop
    assert svc["CPUSchedulingPolicy"] == "fifo"
    prio = int(svc["CPUSchedulingPriority"])
    assert 1 <= prio <= 99 and int(svc["LimitRTPRIO"]) >= prio
    assert svc["LimitMEMLOCK"] == "infinity"
    assert _cpus(svc["CPUAffinity"])
    assert u["Install"]["WantedBy"] == "multi-user.target"


def test_restart_policy_is_documented_as_coming_up_idle():
    text = UNITS["controller"].read_text()
    assert "IDLE" in text and "never" in text.lower()


@pytest.mark.parametrize("config", ["hil-vcan0.toml", "rig-can0.toml", "rig-daq.toml"])
def test_controller_unit_permits_what_the_config_asks(config):
    """The loop thread's priority and CPU must be allowed by the unit it runs under."""
    svc = _unit(UNITS["controller"])["Service"]
    loop = C.load_config(DEPLOY / "config" / config).loop
    assert loop.sched_fifo_priority <= int(svc["LimitRTPRIO"])
    assert loop.sched_fifo_priority > int(svc["CPUSchedulingPriority"])  # the loop outranks the rest
    assert set(loop.cpu_affinity) <= _cpus(svc["CPUAffinity"])
    assert loop.mlockall and svc["LimitMEMLOCK"] == "infinity"
    assert C.load_config(DEPLOY / "config" / config).recording.dir.startswith("/var/lib/shaketable")
    assert _unit(UNITS["controller"])["Service"]["StateDirectory"] == "shaketable"


def test_can_link_unit_and_user_files():
    u = _unit(DEPLOY / "systemd" / "shaketable-can@.service")
    assert u["Service"]["Type"] == "oneshot" and "--bring-up %i" in u["Service"]["ExecStart"]
    lines = [ln for ln in (DEPLOY / "sysusers.d" / "shaketable.conf").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    assert lines and lines[0].split()[:2] == ["u", "shaketable"]
    limits = (DEPLOY / "limits.d" / "99-shaketable.conf").read_text()
    assert re.search(r"^@shaketable\s+-\s+rtprio\s+\d+", limits, re.M)
    assert re.search(r"^@shaketable\s+-\s+memlock\s+unlimited", limits, re.M)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_units_pass_systemd_analyze_syntax(tmp_path):
    # `verify` also wants the binaries and users to exist; only unknown keys/sections fail here.
    for path in [*UNITS.values(), DEPLOY / "systemd" / "shaketable-can@.service"]:
        r = subprocess.run(["systemd-analyze", "verify", "--man=no", str(path)],
                           capture_output=True, text=True, timeout=60)
        bad = [ln for ln in r.stderr.splitlines()
               if "Unknown key" in ln or "Unknown section" in ln or "Invalid" in ln]
        assert not bad, bad


# -- prepare-control-pc.sh --------------------------------------------------------------------
def _dry_run(*args: str) -> subprocess.CompletedProcess:
    assert "--dry-run" in args  # never let a test change the machine
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=60)


def test_script_is_executable_bash():
    assert SCRIPT.stat().st_mode & 0o111
    assert SCRIPT.read_text().startswith("#!/usr/bin/env bash")
    r = subprocess.run(["bash", "-n", str(SCRIPT)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_dry_run_hil_prints_the_vcan_steps():
    r = _dry_run("--hil", "--dry-run")
    assert r.returncode == 0, r.stderr
    out = r.stdout
    for step in ("modprobe vcan", "ip link add dev vcan0 type vcan", "ip link set up vcan0",
                 "systemd-sysusers", "/etc/security/limits.d/99-shaketable.conf",
                 "shaketable-plant-sim.service", "shaketable-controller.service",
                 "isolcpus=", "nohz_full=", "rcu_nocbs="):
        assert step in out, step
    # Nothing is executed in a dry run: every action is a "would ..." line.
    assert not [ln for ln in out.splitlines() if ln.startswith("+ ")]


def test_dry_run_rig_prints_the_can0_steps():
    r = _dry_run("--rig", "--dry-run")
    assert r.returncode == 0, r.stderr
    out = r.stdout
    for step in ("ip link set can0 type can bitrate 1000000", "ip link set up can0",
                 "shaketable-can@can0.service", "rig-can0.toml"):
        assert step in out, step
    assert "vcan" not in out.replace("shaketable-can@", "")  # no virtual bus on the rig
    assert "shaketable-plant-sim.service" not in out        # nor a simulator on the real bus
    assert not [ln for ln in out.splitlines() if ln.startswith("+ ")]


def test_script_refuses_unclear_requests():
    r = _dry_run("--dry-run")
    assert r.returncode == 2 and "choose --hil" in r.stderr
    r = _dry_run("--rig", "--can", "vcan0", "--dry-run")
    assert r.returncode == 2 and "real CAN interface" in r.stderr
    r = _dry_run("--hil", "--bitrate", "fast", "--dry-run")
    assert r.returncode == 2 and "--bitrate" in r.stderr


def test_readme_walks_through_the_installation():
    text = (DEPLOY / "README.md").read_text()
    for must in ("prepare-control-pc.sh", "shaketable-controller.service",
                 "shaketable-plant-sim.service", "hil-vcan0.toml", "rig-can0.toml", "rig-daq.toml",
                 "isolcpus", "IDLE", "--dry-run"):
        assert must in text, must
