"""The study executor: the same results in case order on every back end, failures reported
with their cause without losing the other cases, and bad executor options refused in one
line naming the option, on every command that has them."""

from __future__ import annotations

import math

import pytest

from controller.study.executor import Executor, ExecutorError, Failure, dask_available

needs_dask = pytest.mark.skipif(not dask_available(), reason="needs Dask distributed (pip install '.[dask]')")


def checked_root(x: float) -> float:
    """A pure case function with a known answer, and a known failure for negative input."""
    if x < 0:
        raise ValueError(f"negative input {x:g}\n(second line of the message)")
    return math.sqrt(x)


ITEMS = [4.0, 9.0, -1.0, 2.0, 16.0, -5.0, 0.25]


@pytest.mark.parametrize("kind,jobs", [("pool", 1), ("pool", 2), pytest.param("dask", 2, marks=needs_dask)])
def test_results_in_order_and_failures_with_cause(kind, jobs):
    seen = []
    logged = []
    run = Executor(kind, jobs=jobs, log=logged.append).map(
        checked_root, ITEMS, labels=[f"x={x:g}" for x in ITEMS],
        progress=lambda done, total, i, outcome: seen.append((done, total, i, outcome)))
    assert run.results == [2.0, 3.0, None, math.sqrt(2.0), 4.0, None, 0.5]
    assert [(f.index, f.label) for f in sorted(run.failures, key=lambda f: f.index)] == [(2, "x=-1"), (5, "x=-5")]
    for f in run.failures:
        assert f.error.startswith("ValueError: negative input") and "\n" not in f.error
    assert len(logged) == 2 and all("failed: ValueError" in line for line in logged)
    # progress: once per case, counting up, each with its own index and outcome
    assert [s[0] for s in seen] == list(range(1, len(ITEMS) + 1))
    assert sorted(s[2] for s in seen) == list(range(len(ITEMS)))
    for _, total, i, outcome in seen:
        assert total == len(ITEMS)
        assert isinstance(outcome, Failure) if ITEMS[i] < 0 else outcome == math.sqrt(ITEMS[i])


@needs_dask
def test_dask_cluster_is_reused_inside_with_and_listens_on_loopback():
    ex = Executor("dask", jobs=1 + 1)
    with ex:
        a = ex.map(checked_root, [1.0, 4.0])
        client = ex._client
        b = ex.map(checked_root, [9.0])
        assert ex._client is client  # one cluster for both maps (the tuner maps per generation)
        hosts = {addr.split("://")[1].rsplit(":", 1)[0] for addr in client.scheduler_info()["workers"]}
        assert hosts == {"127.0.0.1"}
        assert client.scheduler.address.startswith("tcp://127.0.0.1:")
    assert ex._client is None and a.results == [1.0, 2.0] and b.results == [3.0]


@pytest.mark.parametrize("kwargs,word", [
    ({"jobs": 0}, "--jobs"), ({"jobs": -3}, "--jobs"), ({"kind": "threads"}, "--executor"),
    ({"scheduler": "localhost:8786"}, "--scheduler"), ({"scheduler": "tcp://127.0.0.1:99999"}, "--scheduler"),
    ({"scheduler": "tcp://127.0.0.1:8786", "kind": "pool"}, "--scheduler"),
])
def test_bad_options_raise_naming_the_option(kwargs, word):
    with pytest.raises(ExecutorError, match=word):
        Executor(**kwargs)


def _one_line_error(argv, capsys, word):
    from controller.cli import main
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and word in err[0], (argv, err)
    return err[0]


@pytest.mark.parametrize("jobs", ["0", "-3"])
@pytest.mark.parametrize("command", [
    ["campaign", "--records", "nacc1", "--masses", "0", "--controllers", "tvc-paper", "--no-figures"],
    ["tune", "--budget", "20", "--only", "tvc"],
    ["tune", "--robust", "--budget", "20", "--only", "tvc"],
    ["sweep", "--spec", "deploy/studies/robustness.toml", "--limit", "1"],
    ["bench", "sim", "--skip-campaign", "--steps", "10"],
    ["bench", "study", "--cases", "1"],
    ["ablate", "--records", "nacc1", "--masses", "0"],
])
def test_jobs_below_one_refused_everywhere(command, jobs, tmp_path, capsys, monkeypatch):
    from conftest import REPO_ROOT
    monkeypatch.chdir(REPO_ROOT)
    out = ["--out", str(tmp_path / ("x.json" if command[0] == "bench" else "out"))]
    line = _one_line_error(command + out + ["--jobs", jobs], capsys, "--jobs")
    assert jobs in line
    assert not (tmp_path / "out" / "results.csv").exists()


def test_unreachable_scheduler_is_one_line(tmp_path, capsys, monkeypatch):
    import socket
    from conftest import REPO_ROOT
    monkeypatch.chdir(REPO_ROOT)
    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    if not dask_available():
        pytest.skip("needs Dask distributed")
    _one_line_error(["sweep", "--spec", "deploy/studies/robustness.toml", "--limit", "1", "--out",
                     str(tmp_path / "o"), "--scheduler", f"tcp://127.0.0.1:{port}"], capsys, "--scheduler")


@pytest.mark.parametrize("option", ["--records", "--masses", "--controllers"])
def test_campaign_empty_selection_refused_and_earlier_results_kept(option, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    earlier = '{"runs": ["earlier results"]}'
    (out / "summary.json").write_text(earlier)
    argv = ["campaign", "--records", "nacc1", "--masses", "0", "--controllers", "tvc-paper", "--jobs", "1",
            "--no-figures", "--out", str(out)]
    argv[argv.index(option) + 1] = ""
    line = _one_line_error(argv, capsys, option)
    assert "empty" in line
    assert (out / "summary.json").read_text() == earlier
    assert not (out / "tables.md").exists()
