"""Sensor-noise seeds of the runs of the accuracy methods.

Every simulated run draws its sensor noise from its own seed, so that an iterative method
cannot learn the noise of a run it has seen (the error it corrects must be the plant's, not a
noise realisation it would meet again).  A seed is the CRC-32 of a label that names the
run: ``"record/mass_kg/method/run"``, e.g. ``"taft/7500/iter/3"`` (the run of iteration 3
of Taft at 7.5 t) or ``"taft/7500/comp-adaptive-damage/run"``.  An identification belongs to
a rig set-up, not a record: ``"identify/7500/mrac+tvc:committed:paper/run"``.  The paper campaign's seed is the CRC-32 of
``"record/mass_kg"`` (:attr:`controller.campaign.Case.seed`), which no label here equals, so
the methods never reuse the paper runs' noise either.
"""

from __future__ import annotations

import zlib


def run_seed(record: str, mass_kg: float, method: str, run: str | int) -> int:
    """The sensor-noise seed of one run (see module docstring)."""
    return zlib.crc32(f"{record}/{mass_kg:.0f}/{method}/{run}".encode())
