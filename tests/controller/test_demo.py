"""``shaketable demo`` end to end, as a user runs it: a subprocess, three child processes (CAN
bus, HIL simulator, service), the operator over ZeroMQ, a report, and nothing left running.

Lockstep, so the run is deterministic; the default motion is 10.6 s of simulated time.

Leftover processes are found by an environment marker the test gives the demo: every child
inherits it, and /proc/<pid>/environ still shows it after a child has been re-parented (which
a parent-chain walk would miss once the demo itself has exited).
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from controller import demo
from controller.service import config as C
from plant_sim import hil

pytestmark = pytest.mark.timeout(240)

MARKER = "SHAKETABLE_DEMO_TEST_MARKER"


def _shaketable() -> list[str]:
    script = Path(sys.executable).with_name("shaketable")
    return [str(script)] if script.exists() else [sys.executable, "-m", "controller.cli"]


def _marked_pids(token: str) -> list[int]:
    """Live processes whose environment carries this test's marker."""
    needle = f"{MARKER}={token}".encode()
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            env = (entry / "environ").read_bytes()
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue  # gone, or not ours to read
        if needle in env.split(b"\0") and state != "Z":
            pids.append(int(entry.name))
    return pids


def _wait_no_marked(token: str, timeout_s: float = 10.0) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while (left := _marked_pids(token)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


class DemoRun:
    """The demo as a subprocess in its own session (so a failed test can end all of it)."""

    def __init__(self, tmp_path: Path, *args: str):
        self.token = uuid.uuid4().hex
        self.cwd = tmp_path
        env = dict(os.environ, **{MARKER: self.token})
        # A runner that started the suite in the background (nohup, `cmd &`) hands its
        # children SIGINT ignored, and Python keeps an inherited SIG_IGN; the Ctrl-C test
        # needs the demo to see SIGINT as a terminal user's demo would.
        self.proc = subprocess.Popen([*_shaketable(), "demo", *args], cwd=tmp_path, env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     start_new_session=True,
                                     preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        self.lines: list[str] = []

    def read_until(self, pattern: str, timeout_s: float) -> str | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                return None
            self.lines.append(line.rstrip("\n"))
            if re.search(pattern, line):
                return line
        return None

    def finish(self, timeout_s: float) -> tuple[int, str]:
        try:
            out, _ = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill_all()
            out, _ = self.proc.communicate()
            pytest.fail("demo did not finish in time:\n" + "\n".join(self.lines) + (out or ""))
        self.lines += (out or "").splitlines()
        return self.proc.returncode, "\n".join(self.lines)

    def kill_all(self) -> None:
        # Only what this test started: the demo's session, then anything carrying its marker.
        for pid in [self.proc.pid, *_marked_pids(self.token)]:
            try:
                os.kill(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass


@pytest.fixture
def run_demo(tmp_path):
    runs: list[DemoRun] = []

    def start(*args: str) -> DemoRun:
        r = DemoRun(tmp_path, *args)
        runs.append(r)
        return r

    yield start
    for r in runs:
        if r.proc.poll() is None or _marked_pids(r.token):
            r.kill_all()
            r.proc.wait(10)


def _field(out: str, label: str) -> str:
    m = re.search(rf"^\s+{re.escape(label)}\s+(.+?)\s*$", out, re.M)
    assert m, f"no {label!r} line in:\n{out}"
    return m.group(1)


def _check_finished_cleanly(run: DemoRun, out: str) -> None:
    assert "stopped 3 process(es): service 0, plant simulator 0, can-bus 0" in out, out
    for pid in map(int, re.findall(r"pid (\d+)", out)):
        assert not Path(f"/proc/{pid}").exists() or \
            Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z", pid
    assert _wait_no_marked(run.token) == [], "processes of the demo are still running"


# -- end to end -------------------------------------------------------------------------------
def test_demo_default_motion_end_to_end(run_demo, tmp_path):
    import h5py

    out_dir = tmp_path / "run"
    run = run_demo("--out", str(out_dir))
    t0 = time.monotonic()
    rc, out = run.finish(200)
    wall = time.monotonic() - t0
    assert rc == 0, out
    # The steps are shown as they happen, with live values in between.
    for step in ("[1/6] CAN loopback bus", "[2/6] plant simulator", "[3/6] controller service",
                 "[4/6] arm, load", "[5/6] start", "[6/6] disarm"):
        assert step in out, step
    assert re.search(r"RUNNING\s+t\s+[\d.]+/10\.56 s .*acc des .* meas .* disp .* valve ", out), out
    assert "ARMED -> RUNNING" in out and "STOPPING -> ARMED" in out
    assert "run ended: completed" in out
    assert re.search(r"\[6/6\] disarm\s+IDLE", out)

    nrms = float(_field(out, "NRMS (time domain)").split()[0])
    assert math.isfinite(nrms) and 0.0 < nrms < 30.0
    # The run ends with the return to centre (the motion itself leaves the table ~69 mm off).
    assert abs(float(_field(out, "table at the end").split()[0])) < 1.0
    for label in ("frequency error", "peak error", "convergence time"):
        _field(out, label)
    report = Path(_field(out, "report"))
    recording = Path(_field(out, "recording"))
    assert report.is_file() and report.parent.parent == out_dir.resolve()
    assert {"overview.png", "spectra.png", "convergence.png"} <= {p.name for p in report.parent.glob("*.png")}
    assert recording.is_file() and recording.suffix == ".h5"
    for name in ("service.toml", "plant-sim.toml", "service.log", "plant-sim.log", "can-bus.log",
                 "summary.json"):
        assert (out_dir / name).is_file(), name

    with h5py.File(recording, "r") as f:
        attrs = dict(f.attrs)
        assert attrs["controller_kind"] == "mrac+tvc"
        assert attrs["record_name"] == "default"
        assert attrs["driver_backend"] == "can" and attrs["clock"] == "lockstep"
        assert bool(attrs["complete"])
    from controller.service.recorder import read_recording
    rec = read_recording(recording)
    running = rec["state"] == 2  # RUNNING rows: the whole motion was played
    assert int(running.sum()) == 10560
    assert np.all(np.isfinite(rec["acc_m_s2"]))

    _check_finished_cleanly(run, out)
    print(f"demo wall time {wall:.1f} s")


def test_demo_text_record_with_units_and_dt(run_demo, tmp_path):
    """A column-text record needs --units/--dt; the demo hands it to the service as a
    self-describing CSV (load has no units/dt), and the mass goes to the simulator."""
    t = np.arange(0.0, 3.0, 0.01)
    acc_g = 0.08 * np.sin(2 * np.pi * 2.0 * t) * np.sin(np.pi * t / t[-1]) ** 2
    src = tmp_path / "burst.txt"
    np.savetxt(src, acc_g, header="2 Hz burst, g, dt = 0.01 s")
    out_dir = tmp_path / "txt"
    run = run_demo("--record", str(src), "--units", "g", "--dt", "0.01", "--mass", "1000",
                   "--controller", "tvc-paper", "--seed", "3", "--out", str(out_dir))
    rc, out = run.finish(150)
    assert rc == 0, out
    csv = out_dir / "motion" / "burst.csv"
    assert csv.is_file()
    from controller.motion import resolve
    gm = resolve(csv)
    assert np.allclose(gm.acc_m_s2, acc_g * 9.80665, rtol=0, atol=1e-12) and gm.dt_s == 0.01
    assert hil.load_config(out_dir / "plant-sim.toml")["plant"]["specimen_mass_kg"] == 1000.0
    assert "burst: " in out and "tvc-paper" in out
    float(_field(out, "NRMS (time domain)").split()[0])
    assert Path(_field(out, "recording")).is_file()
    _check_finished_cleanly(run, out)


def test_ctrl_c_during_the_run_stops_the_run_and_every_process(run_demo, tmp_path):
    run = run_demo("--out", str(tmp_path / "int"))
    assert run.read_until(r"ARMED -> RUNNING", 120), "\n".join(run.lines)
    assert run.read_until(r"RUNNING\s+t\s+[1-9]", 60), "\n".join(run.lines)
    run.proc.send_signal(signal.SIGINT)
    rc, out = run.finish(60)
    assert rc == 130, out
    assert "interrupted (Ctrl-C)" in out and "stop sent" in out
    _check_finished_cleanly(run, out)


# -- options ----------------------------------------------------------------------------------
@pytest.mark.parametrize("args, message", [
    (["--mass", "-5"], "--mass must be between 0 and 100000 kg"),
    (["--scale", "0"], "--scale must be > 0"),
    (["--timeout", "0"], "--timeout must be > 0"),
    (["--record", "no-such-motion"], "unknown motion 'no-such-motion'"),
    (["--record", "missing.at2"], "no such file"),
    (["--record", "default", "--units", "g"], "--units and --dt apply to a record file"),
    (["--can-channel", "can0"], "must be a virtual SocketCAN interface"),
    (["--rate-hz", "500"], "invalid choice: 500"),
    (["--controller", "pid"], "invalid choice: 'pid'"),
])
def test_bad_options_are_one_line_before_anything_starts(tmp_path, monkeypatch, capsys, args, message):
    # In-process through the real router (the same code path as the console script, without
    # a second of interpreter start-up per case).
    from controller import cli

    monkeypatch.chdir(tmp_path)
    try:
        rc = cli.main(["demo", *args])
    except SystemExit as exc:  # argparse's own usage errors
        rc = exc.code
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2 and err, err
    assert message in err[-1] and err[-1].startswith("shaketable demo: error: "), err
    assert not (tmp_path / "demo-out").exists()  # no run folder, so no process either


def test_a_text_record_without_units_names_the_options(tmp_path):
    """The same through the console script, as a user sees it."""
    src = tmp_path / "rec.txt"
    np.savetxt(src, np.zeros(100))
    r = subprocess.run([*_shaketable(), "demo", "--record", str(src)], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--dt S and --units U" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


# -- the configs it writes --------------------------------------------------------------------
@pytest.mark.parametrize("extra", [[], ["--realtime"], ["--can-channel", "vcan0", "--realtime"],
                                   ["--rate-hz", "2000", "--mass", "6000", "--controller", "mrac"]])
def test_written_configs_load_with_the_loaders(tmp_path, extra):
    import argparse

    from controller.service.core import build_driver
    from plant_sim.params import load_plant_params

    p = argparse.ArgumentParser()
    demo.add_arguments(p)
    args = p.parse_args(extra)
    url = "vcan0" if args.can_channel else "ws://127.0.0.1:45678/"
    (tmp_path / "s.toml").write_text(demo.service_toml(url, args, tmp_path / "rec dir"))
    (tmp_path / "p.toml").write_text(demo.plant_sim_toml(url, args))
    cfg = C.load_config(tmp_path / "s.toml")
    sim = hil.load_config(tmp_path / "p.toml")
    assert cfg.loop.clock == ("timer" if args.realtime else "lockstep")
    assert sim["hil"]["mode"] == ("realtime" if args.realtime else "lockstep")
    assert cfg.loop.rate_hz == sim["plant"]["rate_hz"] == args.rate_hz
    assert cfg.driver.can["channel"] == sim["transport"]["channel"] == url
    assert cfg.controller.kind == args.controller
    assert cfg.recording.dir == str(tmp_path / "rec dir")
    assert cfg.operator.command_endpoint == "tcp://127.0.0.1:*"  # the OS picks a free port
    d = build_driver(cfg, load_plant_params(), 0.0)
    assert d.lockstep is (not args.realtime)
