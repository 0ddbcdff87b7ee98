"""The README's fault matrix, generated from what the fault tests measured.

tests/drivers/test_rig_fault_matrix.py injects each fault into a lockstep run of the service and
measures the trip, the tier, the valve state reached and the time to reach it.  Each test
checks that the README's row for its fault is the row :func:`render_row` makes of the
measurement, so the README cannot drift from the behaviour.  When the behaviour changes on
purpose, regenerate the table from the tests' records::

    SHAKETABLE_FAULT_RECORDS=/tmp/faults.jsonl .venv/bin/python -m pytest -q tests/drivers/test_rig_fault_matrix.py
    .venv/bin/python tests/fault_matrix.py /tmp/faults.jsonl      # rewrites README.md's table

(the first command fails on the rows that changed, and still writes every record).
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"
START, END = "<!-- fault-matrix:start -->", "<!-- fault-matrix:end -->"
HEADER = ("| fault | injected as | trips, in order | tier reached | valve state reached | valve commanded after "
          "| spool at its hold position after | hydraulics |\n"
          "| --- | --- | --- | --- | --- | --- | --- | --- |")


@dataclass(frozen=True)
class FaultRecord:
    """One measured fault: times are from the fault's onset, in simulated time."""

    fault: str
    injected_as: str
    cause: str
    tier: str
    valve_mode: str
    valve_commanded_ms: float
    spool_at_hold_ms: float
    hydraulics: str


def render_row(r: FaultRecord) -> str:
    causes = " → ".join(f"`{c}`" for c in r.cause.split(" → "))
    return (f"| {r.fault} | {r.injected_as} | {causes} | {r.tier.replace('_', ' ')} | "
            f"{r.valve_mode.upper()} | {r.valve_commanded_ms:.0f} ms | {r.spool_at_hold_ms:.0f} ms | "
            f"{r.hydraulics} |")


def render(records: list[FaultRecord]) -> str:
    return "\n".join([HEADER, *(render_row(r) for r in records)])


def readme_rows(text: str | None = None) -> dict[str, str]:
    """fault -> its README row, from the block between the markers."""
    text = README.read_text() if text is None else text
    block = text[text.index(START) + len(START):text.index(END)]
    rows = [line.strip() for line in block.strip().splitlines()[2:] if line.strip()]
    return {row.split("|")[1].strip(): row for row in rows}


def append_record(path: str | Path, record: FaultRecord) -> None:
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(json.dumps(asdict(record)) + "\n")


def read_records(path: str | Path) -> list[FaultRecord]:
    out: dict[str, FaultRecord] = {}
    for line in Path(path).read_text().splitlines():
        if line.strip():
            r = FaultRecord(**json.loads(line))
            out[r.fault] = r  # the latest record of a fault wins
    return list(out.values())


def write_readme(records: list[FaultRecord], order: list[str] | None = None) -> None:
    if order:
        rank = {name: i for i, name in enumerate(order)}
        records = sorted(records, key=lambda r: rank.get(r.fault, len(rank)))
    text = README.read_text()
    i, j = text.index(START) + len(START), text.index(END)
    README.write_text(text[:i] + "\n\n" + render(records) + "\n\n" + text[j:])


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: fault_matrix.py RECORDS.jsonl", file=sys.stderr)
        return 2
    from test_rig_fault_matrix import FAULT_NAMES

    write_readme(read_records(argv[0]), FAULT_NAMES)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
