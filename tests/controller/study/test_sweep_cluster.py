"""`shaketable sweep` on a real Dask cluster: a `dask scheduler` and two `dask worker`
processes on loopback (ports chosen free at run time, dashboards on loopback too).

* the sweep run through ``--scheduler`` gives results.csv equal, byte for byte, to the same
  sweep on a local process pool, and its numbers are those the public pieces compute;
* a worker killed (SIGKILL) mid-sweep: the sweep still finishes, every case is present once,
  and the results are still those of the undisturbed run.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from controller.study.executor import dask_available

from conftest import REPO_ROOT

pytestmark = pytest.mark.skipif(not dask_available(), reason="needs Dask distributed (pip install '.[dask]')")

BIN = Path(sys.executable).parent
DURATION_S = 8.0
STUDY = """
[study]
name = "cluster-test"
design = "lhs"
samples = {samples}
seed = 11

[plant]
"specimen.mass_kg" = {{ values = [0.0, 7500.0] }}
"specimen.natural_freq_hz" = {{ range = [3.0, 8.0] }}
"hydraulics.bulk_modulus_pa" = {{ range = [4.9e8, 7.0e8] }}

[motions]
synthetic = [{{ name = "short", spectrum = ["7", "II", 1], seed = 321, duration_s = {duration_s} }}]

[methods]
controllers = ["tvc-paper", "mrac+tvc"]

[metrics]
names = ["nrms_time_pct", "peak_disp_m"]
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LoopbackCluster:
    """A scheduler and two single-threaded workers, each its own process (no nanny, so
    killing a worker's pid kills that worker)."""

    def __init__(self, tmp: Path):
        self.port = _free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.logs = tmp
        self.scheduler = self._spawn("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", str(self.port),
                                                   "--no-dashboard", "--dashboard-address", f"127.0.0.1:{_free_port()}"])
        self.workers = [self._spawn(f"worker{i}", ["worker", self.address, "--host", "127.0.0.1", "--nthreads", "1",
                                                   "--no-nanny", "--name", f"w{i}", "--no-dashboard",
                                                   "--dashboard-address", f"127.0.0.1:{_free_port()}",
                                                   "--death-timeout", "60"])
                        for i in range(2)]
        from distributed import Client
        with Client(self.address, timeout="60s") as client:
            client.wait_for_workers(2, timeout=60)

    def _spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        log = open(self.logs / f"{name}.log", "w")
        return subprocess.Popen([str(BIN / "dask"), *args], stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT)

    def close(self) -> None:
        for p in self.workers + [self.scheduler]:
            if p.poll() is None:
                p.terminate()
        for p in self.workers + [self.scheduler]:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    c = LoopbackCluster(tmp_path_factory.mktemp("cluster-logs"))
    yield c
    c.close()


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    """20 plants x 1 motion x 2 controllers = 40 cases of about 0.1 s each."""
    p = tmp_path_factory.mktemp("study") / "study.toml"
    p.write_text(STUDY.format(samples=20, duration_s=DURATION_S))
    return p


@pytest.fixture(scope="module")
def reference(study, tmp_path_factory) -> str:
    """results.csv of the same sweep on a local process pool (in this process's CLI entry)."""
    from controller.cli import main
    out = tmp_path_factory.mktemp("reference")
    assert main(["sweep", "--spec", str(study), "--out", str(out), "--no-figures", "--executor", "pool",
                 "--jobs", "2"]) == 0
    return (out / "results.csv").read_text()


def _sweep_cmd(spec: Path, out: Path, *extra: str) -> list[str]:
    return [str(BIN / "shaketable"), "sweep", "--spec", str(spec), "--out", str(out), "--no-figures", *extra]


def _own_nrms(row: dict) -> float:
    """The case recomputed from the public pieces: nominal plant with the row's values put in."""
    from controller.api import build_controller
    from controller.metrics import nrms_time_pct
    from controller.motion import prepare
    from controller.motion.synthetic import GB50011Spectrum, SYNTHETIC_DT_S, synthesize
    from controller.runner import run_case
    from drivers.sim import InProcessDriver
    from plant_sim.params import load_plant_params

    nominal = load_plant_params()
    plant = dataclasses.replace(
        nominal, specimen=dataclasses.replace(nominal.specimen, natural_freq_hz=row["specimen.natural_freq_hz"]),
        hydraulics=dataclasses.replace(nominal.hydraulics, bulk_modulus_pa=row["hydraulics.bulk_modulus_pa"]))
    # the synthetic motion's envelope: 0.08 and 0.6 of the duration, decay 8.75 / duration (spec.py)
    d = DURATION_S
    gm = synthesize(GB50011Spectrum("7", "II", 1), d, SYNTHETIC_DT_S, 321, (0.08 * d, 0.6 * d, 8.75 / d), name="short")
    ctrl = build_controller(row["controller"], 1e-3)
    ctrl.load(prepare(gm, 1000.0, scale=row["scale"]).acc_m_s2)
    res = run_case(ctrl, InProcessDriver(1000.0, row["specimen.mass_kg"], seed=int(row["seed"]), params=plant),
                   record_signals=False)
    return nrms_time_pct(res.desired_m_s2, res.acc_m_s2)


def test_sweep_on_scheduler_equals_local_run(cluster, study, reference, tmp_path):
    from controller.study.sweep import read_csv

    remote = subprocess.run(_sweep_cmd(study, tmp_path / "remote", "--scheduler", cluster.address),
                            capture_output=True, text=True, timeout=300, cwd=REPO_ROOT)
    assert remote.returncode == 0, remote.stderr
    assert f"Dask cluster at {cluster.address}" in remote.stdout
    assert (tmp_path / "remote" / "results.csv").read_text() == reference
    rows = read_csv(tmp_path / "remote" / "results.csv")
    assert len(rows) == 40 and all(r["status"] == "ok" for r in rows)
    for r in (rows[0], rows[-1]):  # one tvc-paper and one mrac+tvc case, checked independently
        assert r["nrms_time_pct"] == _own_nrms(r)


def test_worker_killed_mid_sweep_every_case_once(cluster, study, reference, tmp_path):
    from controller.study.sweep import read_csv

    proc = subprocess.Popen(_sweep_cmd(study, tmp_path / "killed", "--scheduler", cluster.address),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO_ROOT)
    seen = []
    for line in proc.stdout:  # kill a worker as soon as the first case has finished
        seen.append(line)
        if "[   1/40]" in line:
            os.kill(cluster.workers[0].pid, signal.SIGKILL)
            break
    rest, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert cluster.workers[0].wait(timeout=10) == -signal.SIGKILL
    progress = [line for line in seen + rest.splitlines() if "/40]" in line]
    assert len(progress) == 40 and "[  40/40]" in progress[-1]
    rows = read_csv(tmp_path / "killed" / "results.csv")
    assert sorted(int(r["case"]) for r in rows) == list(range(40))
    assert all(r["status"] == "ok" for r in rows)
    assert (tmp_path / "killed" / "results.csv").read_text() == reference
