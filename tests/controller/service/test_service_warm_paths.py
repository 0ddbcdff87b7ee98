"""Nothing is compiled or loaded by numba inside the loop's cycles.

A numba dispatcher compiles (or loads its disk cache) on its first call for each argument
types; left to the loop, that happens inside a real-time cycle (milliseconds for a cache
load, a hundred or more for a compile).  The loop process's own stall probe
(controller/service/stall_probe.py) records every hold of numba's compiler lock in that
process; a lockstep run that goes through the Python body (IDLE and ARMED cycles, the return
to centre at the end of the motion) and the compiled RUNNING cycle must record none.  Run in
a fresh interpreter, so no earlier test has loaded a dispatcher for it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from conftest import REPO_ROOT

_RUN = r"""
import sys
from pathlib import Path
from test_service_loop_process import _motion, _record_one

print(_record_one(Path(sys.argv[1]), "process", True, _motion(1.5, 1.0))["last"]["end_reason"])
"""


def _probe_rows(tmp_path: Path) -> tuple[list[dict], str]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), str(REPO_ROOT)]),
               SHAKETABLE_STALL_PROBE=str(tmp_path / "probe"),
               SHAKETABLE_STALL_PROBE_US="1e9")  # keep no slow cycle: only numba's rows
    out = subprocess.run([sys.executable, "-c", _RUN, str(tmp_path / "rec")], cwd=REPO_ROOT,
                         env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    files = sorted(tmp_path.glob("probe.*"))
    assert len(files) == 1, files  # the loop process's file, written when its loop ended
    rows = [json.loads(line) for line in files[0].read_text().splitlines()]
    return rows, out.stdout.strip().splitlines()[-1]


def test_the_loop_process_never_enters_numba_while_it_cycles(tmp_path):
    rows, end_reason = _probe_rows(tmp_path)
    assert end_reason == "completed"
    summary = rows[-1]
    assert summary["summary"] and summary["cycles"] > 1500  # the motion, then the recentre
    held = [r for r in rows if r.get("what", "").startswith("numba")]
    # Neither the loop's own code nor the in-process plant (its driver's warm_up runs before
    # the fork) takes numba's compiler lock while the loop cycles.
    assert held == [], held
