"""Runs on the service: a drive (or any load) played by ``shaketable serve`` over ZeroMQ,
measured from its recording.

:func:`service_run_drive` makes the ``run_drive(drive, k)`` of
:func:`controller.accuracy.iterate.iterate` (the same update rule and divergence monitor as
offline): each run writes the drive as a drive file into the service's records directory,
``load``s it, ``arm``s, ``start``s, waits for the run's end and reads the table acceleration
of its RUNNING rows from the recording (the recording must be readable from here: the service
runs on this machine).  A run that does not complete (trip, operator stop) ends the iteration
with :class:`ServiceRunError`; its recording stays where the service wrote it.

Off the real-time path: an operator client like ``shaketable ctl``.
"""

from __future__ import annotations

import datetime as _dt
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from controller.accuracy.drivefile import DriveFile, save_drive


class ServiceRunError(RuntimeError):
    """A run on the service did not complete; the message says why."""


def wait_run_end(client: Any, run_id: str | None, timeout_s: float) -> dict:
    """The service's ``last_run`` once it names ``run_id`` (any, for None) and the table is
    back at rest (not RUNNING or STOPPING: the return to centre is over); ServiceRunError
    after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        st = client.check("status")
        last = st.get("last_run") or {}
        if (run_id is None or last.get("run_id") == run_id) and \
                st["state"].upper() not in ("RUNNING", "STOPPING"):
            return last
        if time.monotonic() > deadline:
            raise ServiceRunError(f"run {run_id} did not end within {timeout_s:g} s")
        time.sleep(0.05)


def simulated_service(client: Any) -> bool:
    """Whether the service drives the simulator (its sensor noise then has a seed to set)."""
    return (client.check("status").get("driver") or {}).get("backend") == "sim"


def run_on_service(client: Any, load_args: dict, timeout_s: float) -> dict:
    """``load`` with ``load_args`` once the table is at rest, arm (if needed), start, wait for
    the run's end, and return its recording read by :func:`controller.report.load_run`
    (RUNNING rows; ``desired_acc_m_s2`` the test's reference, ``drive_acc_m_s2`` what the
    controller played) with its ``recording_path``; ServiceRunError unless it completed."""
    from controller.report import load_run

    wait_run_end(client, None, timeout_s)
    client.check("load", **load_args)
    if client.check("status")["state"].upper() != "ARMED":
        client.check("arm")
    run_id = client.check("start")["run_id"]
    last = wait_run_end(client, run_id, timeout_s)
    if last.get("end_reason") != "completed":
        raise ServiceRunError(f"run {run_id} ended {last.get('end_reason')!r}, not completed "
                              f"(recording {last.get('recording')})")
    rec = load_run(Path(last["recording"]))
    rec["recording_path"] = last["recording"]
    return rec


def play_on_service(client: Any, drive_path: Path, records_dir: Path, *, mass_kg: float,
                    controller: str, timeout_s: float, seed: int | None = None) -> dict:
    """Load ``drive_path`` (under ``records_dir``) and run it (:func:`run_on_service`);
    ``seed``: the simulator's sensor-noise seed of the run (None: the service's own)."""
    args = {"drive": str(Path(drive_path).relative_to(records_dir)), "mass_kg": mass_kg,
            "controller": controller}
    if seed is not None:
        args["seed"] = int(seed)
    return run_on_service(client, args, timeout_s)


def service_run_drive(client: Any, records_dir: Path, desired_m_s2: np.ndarray, rate_hz: float,
                      provenance: dict, *, drive_dir: Path | None = None, label: str = "drive",
                      timeout_s: float = 600.0, seed_of: Callable[[int], int] | None = None
                      ) -> Callable[[np.ndarray, int], np.ndarray]:
    """``run_drive(drive, k)`` for :func:`iterate`: run k's drive file is
    ``<drive_dir>/<label>_<UTC time>_<k>.h5`` (provenance + ``iteration``; ``drive_dir`` under the
    service's ``records_dir``, default that itself), judged against ``desired_m_s2`` (the motion
    at the iteration's amplitude); ``seed_of(k)`` is run k's sensor-noise seed on a simulated
    rig (:mod:`controller.accuracy.seeds`; None: the service's own seed)."""
    records_dir = Path(records_dir)
    drive_dir = Path(drive_dir or records_dir)
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    desired = np.asarray(desired_m_s2, dtype=float)

    def run_drive(drive: np.ndarray, k: int) -> np.ndarray:
        path = drive_dir / f"{label}_{stamp}_{k:02d}.h5"
        seed = None if seed_of is None else seed_of(k)
        prov = {**provenance, "iteration": k, **({} if seed is None else {"sensor_seed": seed})}
        save_drive(DriveFile(np.asarray(drive, float), desired, rate_hz, prov), path)
        rec = play_on_service(client, path, records_dir, mass_kg=provenance["specimen_mass_kg"],
                              controller=provenance["controller"], timeout_s=timeout_s, seed=seed)
        acc = np.asarray(rec["acc_m_s2"], dtype=float)
        if acc.size != desired.size:
            raise ServiceRunError(f"run {k} recorded {acc.size} RUNNING samples for a drive of "
                                  f"{desired.size}")
        return acc

    return run_drive


__all__ = ["ServiceRunError", "play_on_service", "run_on_service", "simulated_service", "service_run_drive", "wait_run_end"]
