"""Bad input through the CLI: `shaketable simulate ...` as a user would run it.

Each case must end with exit status 2 and exactly one line on stderr that names the file (where
there is one) and the problem, with no traceback.  The bad record files are single edits of one
well-formed CSV record, which itself runs (exit 0), so each failure is the edit's doing.

Every case runs in-process through controller.cli.main (the console script's entry point, the
same catch-and-print path); a few also run as a real subprocess of the installed console
script, to check the exit status and stderr of the process itself.  A subprocess costs a
couple of seconds of CPU in imports (scipy, numba), so only those few do.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO_ROOT, SHARED_GROUND_MOTIONS, SHARED_SKIP_REASON

SHAKETABLE = Path(sys.executable).with_name("shaketable")

AT2_HEAD = ("PEER NGA STRONG MOTION DATABASE RECORD\n"
            "Test Event, 1/1/2000, Test Station, 90\n"
            "ACCELERATION TIME SERIES IN UNITS OF G\n")


def _good_csv_lines() -> list[str]:
    t = np.arange(0.0, 6.0, 0.01)
    a = 0.05 * np.sin(np.pi * t / 6.0) ** 2 * np.sin(2 * np.pi * 1.5 * t)
    return ["time,acc (g)"] + [f"{ti:.2f},{ai:.6f}" for ti, ai in zip(t, a)]


def _files(d: Path) -> dict[str, Path]:
    good = _good_csv_lines()
    out = {}

    def put(name: str, lines: list[str] | str) -> None:
        p = d / name
        p.write_text(lines if isinstance(lines, str) else "\n".join(lines) + "\n")
        out[name] = p

    put("good.csv", good)
    put("furlongs.csv", ["time,acc (furlongs)"] + good[1:])
    nan = list(good)
    nan[101] = nan[101].split(",")[0] + ",nan"
    put("nan.csv", nan)
    token = list(good)
    token[57] = token[57].split(",")[0] + ",0.01x"
    put("token.csv", token)
    put("garbage.csv", "Lorem ipsum dolor sit amet,\nconsectetur adipiscing elit\n\x7f\x01 sed do\n")
    put("garbage.at2", "this is not\na strong-motion record\n")
    put("constant_time.csv", ["time,acc (g)"] + [f"1.00,{line.split(',')[1]}" for line in good[1:]])
    put("dt0.at2", AT2_HEAD + "NPTS=    4, DT=   .0000 SEC\n0.01 0.02 0.01 0.0\n")
    put("dtneg.at2", AT2_HEAD + "NPTS=    4, DT=  -.0100 SEC\n0.01 0.02 0.01 0.0\n")
    put("nan.at2", AT2_HEAD + "NPTS=    4, DT=   .0100 SEC\n0.01 NaN 0.01 0.0\n")
    put("plain.txt", [line.split(",")[1] for line in good[1:]])
    big = ["time,acc (g)"] + [f"{line.split(',')[0]},{float(line.split(',')[1]) * 400:.6f}" for line in good[1:]]
    put("huge.csv", big)
    (d / "folder.csv").mkdir()
    out["folder.csv"] = d / "folder.csv"
    locked = d / "locked.csv"
    locked.write_text("\n".join(good) + "\n")
    locked.chmod(0)
    out["locked.csv"] = locked
    return out


# id -> (simulate arguments, file name or None, words the message must hold)
CASES: dict[str, tuple[list[str], str | None, tuple[str, ...]]] = {
    "missing file": (["--record", "{d}/absent.csv"], "absent.csv", ("no such file",)),
    "directory as file": (["--record", "{d}/folder.csv"], "folder.csv", ("cannot read",)),
    "unreadable file": (["--record", "{d}/locked.csv"], "locked.csv", ("cannot read",)),
    "garbage csv": (["--record", "{d}/garbage.csv"], "garbage.csv", ()),
    "garbage at2": (["--record", "{d}/garbage.at2"], "garbage.at2", ("AT2",)),
    "bad token": (["--record", "{d}/token.csv"], "token.csv", ("line 58", "0.01x")),
    "unknown units": (["--record", "{d}/furlongs.csv"], "furlongs.csv", ("units", "furlongs")),
    "zero dt (time column)": (["--record", "{d}/constant_time.csv"], "constant_time.csv", ("dt",)),
    "zero dt (AT2)": (["--record", "{d}/dt0.at2"], "dt0.at2", ("dt", "> 0")),
    "negative dt (AT2)": (["--record", "{d}/dtneg.at2"], "dtneg.at2", ("dt", "> 0")),
    "NaN in csv": (["--record", "{d}/nan.csv"], "nan.csv", ("line 102", "NaN")),
    "NaN in AT2": (["--record", "{d}/nan.at2"], "nan.at2", ("NaN",)),
    "text without dt and units": (["--record", "{d}/plain.txt"], "plain.txt", ("dt", "units")),
    "infeasible file": (["--record", "{d}/huge.csv"], "huge", ("exceeds", "largest scale")),
    "infeasible synthetic": (["--record", "nacc1", "--scale", "10"], "nacc1", ("exceeds", "largest scale")),
    "infeasible kobe": (["--record", "kobe", "--scale", "10"], "kobe", ("exceeds", "largest scale")),
    "unknown controller": (["--record", "nacc1", "--controller", "pid"], None,
                           ("unknown controller", "'pid'", "tvc-paper", "mrac+tvc")),
    "unknown motion": (["--record", "nosuchquake"], None, ("unknown motion", "nosuchquake")),
    "zero scale": (["--record", "{d}/good.csv", "--scale", "0"], None, ("scale",)),
    "negative mass": (["--record", "{d}/good.csv", "--mass", "-5"], None, ("mass",)),
}
NEEDS_SHARED = {"infeasible kobe"}
NEEDS_NON_ROOT = {"unreadable file"}  # root reads a mode-000 file


SUBPROCESS_CASES = ("unknown units", "NaN in csv", "infeasible synthetic", "unknown controller")


@pytest.fixture(scope="module")
def record_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("records")
    _files(d)
    return d


def _args(case: str, d: Path) -> list[str]:
    return ["simulate", *[a.format(d=d) for a in CASES[case][0]]]


def _skip_if_needed(case: str) -> None:
    if case in NEEDS_SHARED and not SHARED_GROUND_MOTIONS.is_dir():
        pytest.skip(SHARED_SKIP_REASON)
    if case in NEEDS_NON_ROOT and os.geteuid() == 0:
        pytest.skip("running as root, which can read a mode-000 file; 'directory as file' covers an unreadable path")


def _check_message(case: str, stderr: str) -> None:
    _, file_name, words = CASES[case]
    assert "Traceback" not in stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    line = lines[0]
    assert line.startswith("shaketable simulate: error: "), line
    if file_name:
        assert file_name in line, line
    for w in words:
        assert w.lower() in line.lower(), (w, line)


def test_well_formed_record_runs(record_dir, capsys):
    from controller.cli import main

    assert main(["simulate", "--record", str(record_dir / "good.csv"), "--controller", "tvc-paper", "--json"]) == 0
    out = capsys.readouterr()
    summary = json.loads(out.out)
    assert Path(summary["record"]).name == "good.csv" and np.isfinite(summary["nrms_time_pct"])


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.shared) if c in NEEDS_SHARED else c
                                  for c in CASES])
def test_bad_input_is_one_line_exit_2(record_dir, capsys, case):
    from controller.cli import main

    _skip_if_needed(case)
    rc = main(_args(case, record_dir))
    out = capsys.readouterr()
    assert rc == 2, (rc, out.err)
    _check_message(case, out.err)


@pytest.fixture(scope="module")
def processes(record_dir):
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}

    def run(case):
        return subprocess.run([str(SHAKETABLE), *_args(case, record_dir)], capture_output=True, text=True,
                              timeout=300, cwd=REPO_ROOT, env=env)

    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(zip(SUBPROCESS_CASES, pool.map(run, SUBPROCESS_CASES)))


@pytest.mark.parametrize("case", SUBPROCESS_CASES)
def test_console_script_bad_input(processes, case):
    r = processes[case]
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stdout
    _check_message(case, r.stderr)


@pytest.mark.parametrize("where", ["inside a regular file", "an existing regular file"])
def test_unusable_output_folder_is_one_line_exit_2(record_dir, tmp_path, capsys, where):
    """--out that cannot be a folder is the user's to fix, like any other bad path."""
    from controller.cli import main

    blocker = tmp_path / "notafolder"
    blocker.write_text("x")
    out = blocker / "run" if where == "inside a regular file" else blocker
    argv = ["simulate", "--record", str(record_dir / "good.csv"), "--controller", "tvc-paper", "--out", str(out)]
    try:
        rc = main(argv)
    except Exception as exc:  # noqa: BLE001 - what a user would see as a traceback
        pytest.fail(f"shaketable {' '.join(argv)} raised {type(exc).__name__}: {exc} (a traceback, exit 1)")
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "notafolder" in lines[0], err


def test_campaign_unusable_output_folder_is_one_line_exit_2(tmp_path, capsys):
    """The same for `shaketable campaign --out` (where a late failure loses every run)."""
    from controller.cli import main

    blocker = tmp_path / "notafolder"
    blocker.write_text("x")
    argv = ["campaign", "--records", "nacc1", "--masses", "0", "--controllers", "tvc-paper", "--jobs", "1",
            "--no-figures", "--out", str(blocker)]
    try:
        rc = main(argv)
    except Exception as exc:  # noqa: BLE001
        pytest.fail(f"shaketable {' '.join(argv)} raised {type(exc).__name__}: {exc} (a traceback, exit 1)")
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "notafolder" in lines[0], err
