"""`shaketable serve` as a real subprocess: start-up, operator commands over ZeroMQ, a clean
SIGTERM stop, and kill -9 mid-run leaving a readable recording up to the last second."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from controller.service.client import OperatorClient
from controller.service.recorder import read_recording

SERVE = [sys.executable, "-m", "controller.cli", "serve"]


def write_config(tmp_path: Path, clock: str) -> Path:
    p = tmp_path / "service.toml"
    p.write_text(f"""
[loop]
rate_hz = 1000
clock = "{clock}"
max_consecutive_overruns = 1000  # a shared host; these tests are not about overruns
[driver.sim]
specimen_mass_kg = 600.0
seed = 3
[recording]
dir = "{tmp_path / 'runs'}"
flush_interval_s = 1.0
[operator]
command_endpoint = "tcp://127.0.0.1:*"
telemetry_endpoint = "tcp://127.0.0.1:*"
[logging]
format = "json"
""")
    return p


class Served:
    """A `shaketable serve` child; its stderr log lines are parsed as JSON."""

    def __init__(self, config: Path):
        self.proc = subprocess.Popen(SERVE + ["--config", str(config)], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True)
        self.lines: list[dict] = []
        ready = self.wait_for("service_ready", timeout_s=60)
        self.client = OperatorClient(ready["command_endpoint"], timeout_s=5.0, retries=1)

    def wait_for(self, event: str, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = self.proc.stderr.readline()
            if not line:
                raise AssertionError(f"serve exited ({self.proc.poll()}) before {event}: "
                                     f"{self.lines[-3:]}")
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                continue
            self.lines.append(entry)
            if entry.get("event") == event:
                return entry
        raise AssertionError(f"no {event} within {timeout_s} s")

    def close(self) -> None:
        self.client.close()
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


@pytest.fixture
def served(tmp_path):
    made = []

    def make(clock: str) -> Served:
        s = Served(write_config(tmp_path, clock))
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


def test_serve_runs_a_record_and_stops_cleanly_on_sigterm(served):
    s = served("lockstep")
    assert s.client.check("ping")["pong"] is True
    s.client.check("load", record="nacc2", scale=0.5)
    s.client.check("arm")
    s.client.check("start")
    ended = s.wait_for("run_ended", timeout_s=60)
    assert ended["end_reason"] == "completed"
    logged = {e["event"] for e in s.lines}
    assert {"service_config", "state_changed", "run_started", "run_ended"} <= logged
    assert next(e for e in s.lines if e["event"] == "service_config")["config"]["loop"]["clock"] \
        == "lockstep"
    s.proc.send_signal(signal.SIGTERM)
    assert s.proc.wait(20) == 0
    rec = read_recording(ended["recording"])
    assert rec["attrs"]["complete"] and rec["attrs"]["record_name"] == "nacc2"


def test_serve_reports_a_bad_config_in_one_line(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[loop]\nrate_hz = 1234\n")
    out = subprocess.run(SERVE + ["--config", str(p)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0
    assert "loop.rate_hz: must be one of 1000, 2000, 4000" in out.stderr


def test_kill_9_mid_run_leaves_a_readable_recording_up_to_the_last_second(served):
    # Timer clock: the run takes real time, so "the last second" is a second of the loop's work.
    s = served("timer")
    s.client.check("load", record="nacc1", scale=0.3)
    s.client.check("arm")
    path = s.client.check("start")["recording"]
    rows = 0
    deadline = time.monotonic() + 60
    while rows < 3000:
        assert time.monotonic() < deadline, "the run made no progress"
        rows = (s.client.check("status").get("run") or {}).get("rows", 0)
        time.sleep(0.02)
    s.proc.send_signal(signal.SIGKILL)
    s.proc.wait(10)
    assert s.proc.returncode == -signal.SIGKILL
    rec = read_recording(path)
    n = rec["t_s"].size
    # every row up to one second (1000 cycles at 1 kHz) before the kill is in the file
    assert n >= rows - 1000, (n, rows)
    np.testing.assert_array_equal(rec["cycle"], np.arange(n))
    assert np.all(np.diff(rec["t_s"]) > 0) and np.all(np.isfinite(rec["acc_m_s2"]))
    assert "complete" not in rec["attrs"]
    assert rec["attrs"]["config"]["loop"]["clock"] == "timer"
    assert rec["attrs"]["record_name"] == "nacc1"
    assert any(e["event"] == "run_started" for e in rec["events"])
