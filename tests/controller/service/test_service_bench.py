"""`shaketable bench loop`: the JSON it writes and its cyclictest parser (no speed asserted)."""

from __future__ import annotations

import argparse
import json
import shutil

import pytest

from controller.service import bench

CYCLICTEST_OUTPUT = """\
# /dev/cpu_dma_latency set to 0us
000000 000000
000001 000010
000002 000870
000003 000100
000004 000010
000050 000009
000400 000001
# Total: 000001000
# Min Latencies: 00001
# Avg Latencies: 00003
# Max Latencies: 00400
# Histogram Overflows: 00000
"""


def test_cyclictest_histogram_percentiles():
    r = bench.parse_cyclictest_histogram(CYCLICTEST_OUTPUT)
    assert r["samples"] == 1000
    assert r["p50_us"] == 2.0
    assert r["p99_us"] == 4.0  # 10 + 870 + 100 + 10 = 990 of 1000 samples at <= 4 us
    assert r["max_us"] == 400.0
    one_fewer = CYCLICTEST_OUTPUT.replace("000004 000010", "000004 000009").replace(
        "000050 000009", "000050 000010")
    assert bench.parse_cyclictest_histogram(one_fewer)["p99_us"] == 50.0
    with pytest.raises(ValueError):
        bench.parse_cyclictest_histogram("# nothing\n")


@pytest.mark.skipif(shutil.which("cyclictest") is None, reason="needs cyclictest (rt-tests)")
def test_bench_writes_the_documented_keys(tmp_path):
    out = tmp_path / "bench.json"
    args = argparse.Namespace(out=str(out), seconds=1.0, rates="1000", priority=0, repeat=2,
                              controller="mrac+tvc", mass_kg=0.0, cpu=None, record=False)
    assert bench.run(args) == 0
    data = json.loads(out.read_text())
    row = data["rates"]["1000"]
    for key in ("wake_p50_us", "wake_p99_us", "wake_max_us", "compute_p99_us", "overruns",
                "cycles", "ratio_p99", "cyclictest_p99_us", "plant_step_p99_us",
                "overruns_per_10k"):
        assert key in row
    assert row["cycles"] > 0 and row["state_during"] == "RUNNING" and row["slices"] == 2
    assert row["cyclictest_p99_us"] >= 0 and row["cyclictest_samples"] == 1000
    # the cycle's own work and the in-process plant's step are reported apart
    assert 0 < row["plant_step_p99_us"] <= row["cycle_compute_p99_us"]


def test_without_cyclictest_the_bench_fails_with_one_line_and_writes_nothing(
        tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    out = tmp_path / "bench.json"
    args = argparse.Namespace(out=str(out), seconds=1.0, rates="1000", priority=0, repeat=1,
                              controller="mrac+tvc", mass_kg=0.0, cpu=None, record=False)
    assert bench.run(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cyclictest not found" in err[0] and "rt-tests" in err[0]
    assert not out.exists()
