"""``shaketable bench can`` runs end to end and writes every documented figure (values are
not judged: the machine is noisy and no test depends on its speed)."""

from __future__ import annotations

import json

from controller import cli


def test_bench_can_writes_all_figures(tmp_path):
    out = tmp_path / "bench.json"
    assert cli.main(["bench", "can", "--out", str(out), "--cycles", "300", "--realtime-s", "0.3",
                     "--priority", "0"]) == 0
    r = json.loads(out.read_text())
    assert r["transport"].startswith("unixcan")
    for key in ("cycle_us_p50", "cycle_us_p99", "round_trip_us_p50", "round_trip_us_p99",
                "lockstep_cycles_per_s"):
        assert r[key] > 0, key
    assert r["cycle_us_p50"] <= r["cycle_us_p99"]
    fast = r["transports"]["unixcan"]
    # The top-level figures are the default transport's, not another's.
    assert r["cycle_us_p99"] == fast["cycle_us"]["p99"]
    assert r["lockstep_cycles_per_s"] == fast["lockstep_cycles_per_s"]
    assert r["realtime_1khz"] == fast["realtime_1khz"]
    for transport in ("unixcan", "remote", "virtual"):
        t = r["transports"][transport]
        assert t["cycle_us"]["n"] == 300 and t["round_trip_us"]["p50"] > 0, transport
    for transport in ("unixcan", "remote"):
        rt = r["transports"][transport]["realtime_1khz"]
        assert rt["cycles"] == 300 and rt["wake_latency_us"]["n"] == 300
        assert 0 <= rt["achieved_rate_hz"] <= rt["loop_rate_hz"]
        assert rt["simulator_syncs"] > 0 and rt["sched_fifo_priority"] == 0
        assert r["transports"][transport]["lockstep_cycles_per_s"] > 0
