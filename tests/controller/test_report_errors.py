"""`shaketable report` on files a user really has: a truncated copy of a recording, a
non-HDF5 file, an --out that is a file.  Each is one line on stderr and exit 2, at once."""

from __future__ import annotations

import pytest

from test_service_core import logs, make_core, motion, run_to_end  # noqa: F401 -- fixtures


@pytest.fixture
def recording(make_core):  # noqa: F811
    core = make_core()
    return run_to_end(core, motion(3.0))["recording"]


def _one_line_exit_2(argv, capsys) -> str:
    from controller.cli import main

    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_a_complete_recording_reports(recording, tmp_path, capsys):
    from controller.cli import main

    assert main(["report", recording, "--out", str(tmp_path / "rep")]) == 0
    assert (tmp_path / "rep" / "report.md").exists()


@pytest.mark.timeout(120)   # guards the former hang (SWMR retries for ever); not a speed limit
def test_a_truncated_recording_fails_at_once_with_one_line(recording, tmp_path, capsys):
    data = open(recording, "rb").read()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(data[: len(data) // 2])
    err = _one_line_exit_2(["report", str(cut), "--out", str(tmp_path / "rep")], capsys)
    assert "cut.h5" in err and "truncated" in err


def test_a_file_that_is_not_hdf5_is_one_line(tmp_path, capsys):
    f = tmp_path / "notes.h5"
    f.write_text("not a recording\n")
    err = _one_line_exit_2(["report", str(f), "--out", str(tmp_path / "rep")], capsys)
    assert "notes.h5" in err and "not an HDF5 file" in err


def test_out_naming_an_existing_file_is_one_line(recording, tmp_path, capsys):
    blocker = tmp_path / "report.txt"
    blocker.write_text("x")
    err = _one_line_exit_2(["report", recording, "--out", str(blocker)], capsys)
    assert "report.txt" in err and "not a directory" in err


@pytest.mark.parametrize("spec", ["nacc1", "default"])
def test_reader_options_for_a_named_motion_are_refused_not_ignored(spec):
    from controller import motion as M

    with pytest.raises(M.RecordError, match="manifest does not name"):
        M.resolve(spec, units="g")
    with pytest.raises(M.RecordError, match="dt_s"):
        M.resolve(spec, dt_s=0.01)


def test_reader_options_for_an_at2_file_are_refused(tmp_path):
    from controller import motion as M

    f = tmp_path / "x.at2"
    f.write_text("PEER\nEv, 1/1/2000, St, 90\nACCELERATION TIME SERIES IN UNITS OF G\n"
                 "NPTS=    4, DT=   .0100 SEC\n0.01 0.02 0.01 0.0\n")
    M.resolve(f)                          # reads without them
    with pytest.raises(M.RecordError, match="units"):
        M.resolve(f, units="m/s2")
