"""Record readers, units, the manifest and resolve().

The real records are checked against INDEX.csv in ../shared/ground_motions, whose NPTS, dt and
PGA were computed by a separate script when the files were collected (SOURCES.md); those tests
skip without ../shared.  Every bad-input case is built in tmp_path.
"""

from __future__ import annotations

import csv
from decimal import Decimal

import numpy as np
import pytest

from controller import motion
from controller.motion import manifest as mf
from controller.motion.records import (G_M_S2, GroundMotion, RecordError, read_at2, read_csv, read_text,
                                       to_m_s2, unit_factor_m_s2)

# -- units -------------------------------------------------------------------------------------

@pytest.mark.parametrize("units, factor", [
    ("g", 9.80665), ("G", 9.80665), ("m/s^2", 1.0), ("m/s2", 1.0), ("m/s**2", 1.0), ("M/S/S", 1.0),
    ("gal", 0.01), ("Gal", 0.01), ("cm/s^2", 0.01), ("cm/s2", 0.01), ("cm/sec^2", 0.01),
    ("mm/s^2", 0.001),
])
def test_unit_spellings(units, factor):
    assert unit_factor_m_s2(units) == factor
    np.testing.assert_allclose(to_m_s2(np.array([1.0, -2.5]), units), [factor, -2.5 * factor])


@pytest.mark.parametrize("units", ["furlong/fortnight^2", "", "ft/s^2", "kg"])
def test_unknown_units_are_refused(units):
    with pytest.raises(RecordError, match="unknown acceleration units"):
        unit_factor_m_s2(units)


def test_one_g_in_gal_and_m_s2_agree():
    assert to_m_s2([980.665], "gal")[0] == pytest.approx(to_m_s2([1.0], "g")[0], rel=1e-15)


# -- readers on small files ------------------------------------------------------------------------

AT2_HEADER = ("PEER NGA STRONG MOTION DATABASE RECORD\n"
              "Test Event, 1/1/2000, Some Station, 90\n"
              "ACCELERATION TIME SERIES IN UNITS OF G\n")


def write(path, text, newline="\n"):
    path.write_bytes(text.replace("\n", newline).encode())
    return path


def test_at2_with_spaced_header_and_crlf(tmp_path):
    values = np.arange(1, 8) * 0.01
    body = "  ".join(f"{v:.7E}" for v in values[:5]) + "\n" + "  ".join(f"{v:.7E}" for v in values[5:]) + "\n"
    f = write(tmp_path / "rec.at2", AT2_HEADER + "NPTS =      7 , DT =   .020 SEC ,\n" + body, "\r\n")
    gm = read_at2(f)
    assert gm.dt_s == 0.02 and gm.n_samples == 7 and gm.units_in == "G"
    np.testing.assert_allclose(gm.acc_m_s2, values * G_M_S2)
    assert gm.provenance["station"] == "Some Station" and gm.provenance["component"] == "90"


def test_text_single_column_with_comments_and_crlf(tmp_path):
    f = write(tmp_path / "a.txt", "% a comment\n# another\n 1.0\n\n-2.0\n3.0\n", "\r\n")
    gm = read_text(f, units="gal", dt_s=0.005)
    np.testing.assert_allclose(gm.acc_m_s2, [0.01, -0.02, 0.03])
    assert gm.dt_s == 0.005 and gm.name == "a"


def test_text_time_column_gives_dt_and_column_selects_component(tmp_path):
    rows = "\n".join(f"{0.02 * (i + 1):.5f}  {i * 0.1:.3f}  {-i * 0.2:.3f}  0.0" for i in range(6))
    f = write(tmp_path / "multi.txt", rows + "\n")
    gm = read_text(f, units="g", time_column=0, column=2)
    assert gm.dt_s == 0.02
    np.testing.assert_allclose(gm.acc_m_s2, -0.2 * np.arange(6) * G_M_S2)
    # a caller's dt must agree with the time column
    with pytest.raises(RecordError, match="disagrees"):
        read_text(f, units="g", time_column=0, column=2, dt_s=0.01)


def test_csv_units_from_header(tmp_path):
    f = write(tmp_path / "c.csv", "time,acc (g)\n0,0\n0.02,0.5\n0.04,-0.25\n")
    gm = read_csv(f)
    assert gm.dt_s == 0.02 and gm.units_in == "g"
    np.testing.assert_allclose(gm.acc_m_s2, [0.0, 0.5 * G_M_S2, -0.25 * G_M_S2])


def test_ground_motion_is_immutable():
    src = np.array([1.0, 2.0])
    gm = GroundMotion("x", src, 0.01)
    src[0] = 99.0
    assert gm.acc_m_s2[0] == 1.0
    with pytest.raises(ValueError):
        gm.acc_m_s2[0] = 5.0


# -- every bad input: RecordError, one line, naming the file ---------------------------------------

BAD_CASES = {
    "non_numeric": (lambda p: write(p / "bad_token.txt", "0.1\n0.2\n0.3x\n"),
                    lambda f: read_text(f, "g", dt_s=0.01), "line 3"),
    "nan": (lambda p: write(p / "has_nan.txt", "0.1\nnan\n"), lambda f: read_text(f, "g", dt_s=0.01), "NaN"),
    "inf": (lambda p: write(p / "has_inf.txt", "0.1\n-inf\n"), lambda f: read_text(f, "g", dt_s=0.01), "infinite"),
    "empty": (lambda p: write(p / "only_comments.txt", "% nothing here\n\n"),
              lambda f: read_text(f, "g", dt_s=0.01), "empty record"),
    "empty_file": (lambda p: write(p / "zero_bytes.txt", ""), lambda f: read_text(f, "g", dt_s=0.01), "empty"),
    "missing_dt": (lambda p: write(p / "no_dt.txt", "0.1\n0.2\n"), lambda f: read_text(f, "g"), "missing dt"),
    "zero_dt": (lambda p: write(p / "zero_dt.txt", "0.1\n0.2\n"), lambda f: read_text(f, "g", dt_s=0.0), "dt must be > 0"),
    "negative_dt": (lambda p: write(p / "neg_dt.txt", "0.1\n0.2\n"), lambda f: read_text(f, "g", dt_s=-0.01), "dt must be > 0"),
    "unknown_units": (lambda p: write(p / "units.txt", "0.1\n0.2\n"), lambda f: read_text(f, "furlongs", dt_s=0.01),
                      "unknown acceleration units"),
    "non_uniform_time": (lambda p: write(p / "gappy.txt", "0.00 1\n0.01 2\n0.02 3\n0.04 4\n0.05 5\n"),
                         lambda f: read_text(f, "g", time_column=0, column=1), "non-uniform time column"),
    "ragged": (lambda p: write(p / "ragged.txt", "1 2\n3 4\n5\n"), lambda f: read_text(f, "g", dt_s=0.01, column=0),
               "line 3: 1 columns"),
    "which_column": (lambda p: write(p / "two_cols.txt", "1 2\n3 4\n"), lambda f: read_text(f, "g", dt_s=0.01),
                     "say which holds the acceleration"),
    "column_out_of_range": (lambda p: write(p / "narrow.txt", "1 2\n3 4\n"),
                            lambda f: read_text(f, "g", dt_s=0.01, column=5), "out of range"),
    "binary": (lambda p: (p / "blob.txt").write_bytes(b"\x00\x01\x02binary") and p / "blob.txt",
               lambda f: read_text(f, "g", dt_s=0.01), "not a text file"),
    "unreadable": (lambda p: p / "does_not_exist.txt", lambda f: read_text(f, "g", dt_s=0.01), "cannot read"),
    "directory": (lambda p: (p / "a_folder.txt").mkdir() or p / "a_folder.txt",
                  lambda f: read_text(f, "g", dt_s=0.01), "cannot read"),
    "npts_mismatch": (lambda p: write(p / "short.at2", AT2_HEADER + "NPTS=      6, DT=   .0100 SEC,\n 1 2 3 4 5\n"),
                      read_at2, "NPTS = 6 but 5 samples"),
    "at2_no_header": (lambda p: write(p / "noheader.at2", AT2_HEADER + "garbage line\n 1 2 3\n"),
                      read_at2, "line 4: no 'NPTS=..., DT=...'"),
    "at2_bad_token": (lambda p: write(p / "tok.at2", AT2_HEADER + "NPTS=  3, DT= .01 SEC,\n 1 2\n 3 q\n"),
                      read_at2, "line 6: non-numeric token 'q'"),
    "at2_zero_dt": (lambda p: write(p / "dt0.at2", AT2_HEADER + "NPTS=  2, DT= .000 SEC,\n 1 2\n"),
                    read_at2, "dt must be > 0"),
    "at2_header_only": (lambda p: write(p / "hdr.at2", AT2_HEADER + "NPTS=  2, DT= .01 SEC,\n"),
                        read_at2, "needs 4 header lines and data"),
    "csv_no_units": (lambda p: write(p / "nounits.csv", "time,acc\n0,1\n0.01,2\n"), read_csv, "units not given"),
    "csv_header_mismatch": (lambda p: write(p / "cols.csv", "time,acc (g)\n0,1,2\n0.01,2,3\n"), read_csv,
                            "header names 2 columns"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_gives_one_line_record_error_naming_the_file(tmp_path, case):
    make, read, expected = BAD_CASES[case]
    f = make(tmp_path)
    with pytest.raises(RecordError) as info:
        read(f)
    msg = str(info.value)
    assert f.name in msg, msg
    assert expected in msg, msg
    assert "\n" not in msg and "\r" not in msg


def test_record_error_is_a_value_error():
    assert issubclass(RecordError, ValueError)


# -- the real records against INDEX.csv ------------------------------------------------------------

def _index_rows(shared):
    with open(shared / "INDEX.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _half_ulp(printed: str) -> float:
    """Half a unit in the last printed digit: the rounding of a published number."""
    exp = Decimal(printed.strip()).as_tuple().exponent
    return 0.5 * 10.0 ** exp


def _read_index_row(shared, row):
    """Read every acceleration column of one INDEX.csv row with the matching reader."""
    path = shared / row["file"]
    units = row["units"].split("(")[0].strip()
    if row["format"] == "PEER NGA AT2":
        return [read_at2(path)]
    if row["format"] == "CSV":
        return [read_csv(path)]
    cols = row["data_columns"].split()
    time_col = 0 if cols[0] == "time_s" else None
    acc_cols = [i for i in range(len(cols)) if i != time_col]
    dt = None if time_col is not None else float(row["dt_s"])
    return [read_text(path, units, dt_s=dt, column=c, time_column=time_col) for c in acc_cols]


def test_every_indexed_record_reads_with_published_npts_dt_and_pga(shared_dir):
    rows = _index_rows(shared_dir)
    assert len(rows) == 18
    for row in rows:
        motions = _read_index_row(shared_dir, row)
        pgas = row["pga_native"].split("/")
        assert len(motions) == len(pgas), row["file"]
        factor = unit_factor_m_s2(row["units"].split("(")[0].strip())
        for gm, pga in zip(motions, pgas):
            assert gm.n_samples == int(row["npts"]), row["file"]
            assert gm.dt_s == pytest.approx(float(row["dt_s"]), rel=1e-9), row["file"]
            # INDEX gives PGA rounded to its printed digits, in the file's own units.
            assert abs(gm.pga_m_s2 / factor - float(pga)) <= _half_ulp(pga) * (1 + 1e-9), row["file"]


# -- manifest and resolve --------------------------------------------------------------------------

def test_manifest_names_the_five_recorded_paper_motions():
    entries = mf.load_manifest()
    assert set(entries) == set(motion.RECORDED_MOTIONS)
    for e in entries.values():
        assert e.why.strip() and e.event and e.component
    assert motion.PAPER_MOTIONS == ("hachinohe", "kobe", "northridge", "elcentro", "taft",
                                    "nacc1", "nacc2", "nacc3", "nacc4", "nacc5")


@pytest.mark.parametrize("name", ["hachinohe", "kobe", "northridge", "elcentro", "taft"])
def test_resolve_manifest_records_match_index(shared_dir, name):
    gm = motion.resolve(name, records_dir=shared_dir)
    entry = mf.load_manifest()[name]
    row = next(r for r in _index_rows(shared_dir) if r["file"] == entry.file)
    assert gm.name == name
    assert gm.n_samples == int(row["npts"])
    assert gm.dt_s == pytest.approx(float(row["dt_s"]))
    assert gm.pga_g == pytest.approx(float(row["pga_g"]), abs=_half_ulp(row["pga_g"]) * 1.01)
    assert gm.provenance["why"] == entry.why and gm.provenance["file"].endswith(entry.file)


def test_resolve_chooses_the_classic_el_centro_and_true_rate_kobe_and_sylmar(shared_dir):
    assert motion.resolve("elcentro", shared_dir).pga_g == pytest.approx(0.3487, abs=5e-5)
    kobe = motion.resolve("kobe", shared_dir)
    assert kobe.dt_s == 0.02 and kobe.pga_g == pytest.approx(0.8342, abs=5e-5)
    sylmar = motion.resolve("northridge", shared_dir)
    assert sylmar.dt_s == 0.02 and sylmar.pga_g == pytest.approx(0.8431, abs=5e-5)


def test_resolve_file_paths_dispatch_by_extension(shared_dir, tmp_path):
    at2 = motion.resolve(shared_dir / "lomaprieta_1989_corralitos_000_peer_rsn753.at2")
    assert at2.dt_s == 0.005 and at2.n_samples == 7997
    # a file the manifest names is read with the manifest's units and dt
    assert motion.resolve(str(shared_dir / "hachinohe_1968_ns_gal_dt001.txt")).pga_g == pytest.approx(0.2292, abs=5e-5)
    assert motion.resolve(shared_dir / "elcentro_1940_ns_chopra_dt002_g.csv").pga_g == pytest.approx(0.3188, abs=5e-5)


def test_resolve_text_file_without_manifest_entry_needs_dt_and_units(tmp_path):
    f = write(tmp_path / "mine.dat", "0.1\n0.2\n0.3\n")
    with pytest.raises(RecordError, match="give dt_s .* and units") as info:
        motion.resolve(f)
    assert "mine.dat" in str(info.value)
    gm = motion.resolve(f, dt_s=0.01, units="g")
    np.testing.assert_allclose(gm.acc_m_s2, np.array([0.1, 0.2, 0.3]) * G_M_S2)


def test_resolve_unknown_name_and_missing_file(tmp_path):
    with pytest.raises(RecordError, match="unknown motion 'nope'"):
        motion.resolve("nope")
    with pytest.raises(RecordError, match="no such file"):
        motion.resolve(tmp_path / "absent.txt", dt_s=0.01, units="g")


def test_records_dir_from_environment_variable(tmp_path, monkeypatch):
    # A stand-in file under the manifest's name, in a folder named only by the variable.
    write(tmp_path / mf.load_manifest()["hachinohe"].file, "0\n-30\n15\n")
    monkeypatch.setenv(mf.RECORDS_DIR_ENV, str(tmp_path))
    gm = motion.resolve("hachinohe")
    np.testing.assert_allclose(gm.acc_m_s2, [0.0, -0.30, 0.15])
    assert gm.dt_s == 0.01


def test_missing_records_dir_says_how_to_fix_it(tmp_path):
    with pytest.raises(RecordError, match=mf.RECORDS_DIR_ENV) as info:
        motion.resolve("kobe", records_dir=tmp_path / "nowhere")
    assert "nowhere" in str(info.value) and "\n" not in str(info.value)


def test_manifest_validation_rejects_unknown_and_missing_keys(tmp_path):
    bad = write(tmp_path / "m.toml", '[records.x]\nfile = "a"\nformat = "text"\nunits = "g"\ndt_s = 0.01\n'
                'column = 0\nevent = "e"\nstation = "s"\ncomponent = "c"\nwhy = "w"\ncolour = "red"\n')
    with pytest.raises(RecordError, match=r"unknown key\(s\) \['colour'\]"):
        mf.load_manifest(bad)
    missing = write(tmp_path / "m2.toml", '[records.x]\nfile = "a"\n')
    with pytest.raises(RecordError, match="missing key"):
        mf.load_manifest(missing)
