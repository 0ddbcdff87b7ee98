"""``shaketable identify``, ``shaketable iterate`` and ``shaketable ablate`` (offline, simulated rig).

identify: band-limited noise through the controller with the specimen mounted; writes
``frf.h5`` (f, H, coherence, provenance), ``frf.png`` and ``identify.json``.
iterate: identify (or read ``--frf``), then iterate the drive of one record; writes
``drive.h5`` (drive + desired, provenance), ``iterate.json`` and ``iterate.png``.
ablate: see :mod:`controller.accuracy.ablate`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mass", type=float, default=0.0, help="specimen mass [kg] mounted on the table (default 0)")
    p.add_argument("--controller", default="mrac+tvc", help="tvc-paper | tvc-tuned | mrac | mrac+tvc (default mrac+tvc)")
    p.add_argument("--rate-hz", type=float, default=1000.0, help="control rate [Hz] (default 1000)")
    p.add_argument("--plant", default="committed",
                   help="simulated plant variant (plant_sim/params_variants.py; default committed)")
    p.add_argument("--inner", default="paper", choices=("paper", "retuned"),
                   help="inner loop: paper gains, or retuned K_af = K_ar (controller/accuracy/params.toml)")
    p.add_argument("--out", type=Path, required=True, help="output folder")


def add_arguments(p: argparse.ArgumentParser) -> None:
    which = p.prog.split()[-1]
    p.set_defaults(_which=which)
    if which == "ablate":
        from controller.accuracy.ablate import add_arguments as add_ablate
        add_ablate(p)
        return
    _common(p)
    if which == "identify":
        p.add_argument("--rms", type=float, default=None, help="noise level [m/s^2 RMS] (default: params.toml)")
        p.add_argument("--duration", type=float, default=None, help="noise duration [s] (default: params.toml)")
        p.add_argument("--seed", type=int, default=None,
                       help="sensor-noise seed of the run (default 1 offline; on a simulated service "
                            "derived from controller and mass, controller/accuracy/seeds.py)")
        p.add_argument("--service", default=None, metavar="ENDPOINT",
                       help="identify on a running `shaketable serve` (e.g. tcp://127.0.0.1:5555): a "
                            "characterisation run (load characterise), recorded like any run; the "
                            "response is estimated from its recording; --plant and --inner are the "
                            "service's own")
        p.add_argument("--timeout", type=float, default=1800.0,
                       help="with --service: seconds the run may take (default 1800)")
    else:
        p.add_argument("--record", default="elcentro", help="motion name or file (default elcentro)")
        p.add_argument("--records-dir", default=None, help="ground-motion folder (default ../shared/ground_motions)")
        p.add_argument("--scale", type=float, default=1.0, help="record scale factor (default 1)")
        p.add_argument("--frf", type=Path, default=None,
                       help="frequency-response file from `shaketable identify` (offline or --service; "
                            "default: identify first, on the service with --service)")
        p.add_argument("--identify-rms", type=float, default=None,
                       help="without --frf: noise level [m/s^2 RMS] of the identification run first (default: params.toml)")
        p.add_argument("--identify-duration", type=float, default=None,
                       help="without --frf: noise duration [s] of the identification run first, offline or on "
                            "the service (default: params.toml, 400 s)")
        p.add_argument("--iterations", type=int, default=None, help="number of iterations (default: params.toml)")
        p.add_argument("--alpha", type=float, default=None, help="iteration gain (default: params.toml, 0.7)")
        p.add_argument("--iteration-scale", type=float, default=1.0,
                       help="run the iterations at this fraction of the amplitude, then the test at full level")
        p.add_argument("--service", default=None, metavar="ENDPOINT",
                       help="run every iteration on a running `shaketable serve` (e.g. tcp://127.0.0.1:5555): "
                            "each drive is written as a drive file under --records-dir (the service's "
                            "[controller] records_dir), loaded, run and read back from its recording, each "
                            "with a fresh sensor-noise seed on a simulated service")
        p.add_argument("--drive-dir", type=Path, default=None,
                       help="with --service: folder under --records-dir for the drive files (default <records-dir>/drives)")
        p.add_argument("--timeout", type=float, default=600.0, help="with --service: seconds one run may take (default 600)")


def _case(args, record="identify", method="identify"):
    from controller.campaign import Case
    return Case(record, args.mass, args.controller, getattr(args, "scale", 1.0), args.rate_hz,
                getattr(args, "records_dir", None), method=method, plant=args.plant, inner=args.inner)


def _check(args) -> None:
    from controller.api import CONTROLLER_KINDS
    from controller.base import ControllerError
    from plant_sim.params_variants import variant
    if args.controller not in CONTROLLER_KINDS:
        raise ControllerError(f"unknown controller {args.controller!r}; choose one of {', '.join(CONTROLLER_KINDS)}")
    if args.mass < 0:
        raise ValueError("--mass must be >= 0 kg")
    variant(args.plant)
    from controller.campaign_cli import _ensure_out_dir
    _ensure_out_dir(args.out)


def _identify(args) -> int:
    from controller.accuracy import figures
    from controller.accuracy.frf import save_frf
    from controller.accuracy.identify import identify
    from controller.accuracy.methods import build_case_controller, make_driver
    from controller.accuracy.params import load_accuracy_params
    from controller.metrics import json_safe

    _check(args)
    params = load_accuracy_params()
    changes = {k: v for k, v in (("rms_m_s2", args.rms), ("duration_s", args.duration)) if v is not None}
    if any(not v > 0 for v in changes.values()):
        raise ValueError("--rms and --duration must be > 0")
    ident = dataclasses.replace(params.identification, **changes)
    if args.service is not None:
        frf, disp_m, recentre = _identify_on_service(args, ident)
        where = f"service {args.service}, rig {frf.provenance.get('rig')}"
    else:
        case = _case(args)
        seed = 1 if args.seed is None else args.seed
        frf, res = identify(build_case_controller(case), make_driver(case, seed), ident, args.rate_hz,
                            {"rig": f"sim:{args.plant}", "specimen_mass_kg": args.mass, "inner": args.inner,
                             "sensor_seed": seed})
        disp_m, recentre, where = res.disp_m, res.meta.get("recentre"), f"{args.plant} plant"
    save_frf(frf, args.out / "frf.h5")
    figures.frequency_response({f"{args.controller}, {args.mass:.0f} kg": frf},
                               f"closed loop, drive -> table acceleration ({where})", args.out / "frf.png")
    summary = _frf_summary(frf)
    summary.update(peak_disp_m=float(np.max(np.abs(disp_m))), recentre=recentre)
    (args.out / "identify.json").write_text(json.dumps(json_safe(summary), indent=2, allow_nan=False))
    print(f"identified {args.controller} with {args.mass:.0f} kg: |H| {summary['gain_1hz']:.2f} at 1 Hz, "
          f"{summary['gain_5hz']:.2f} at 5 Hz, peak {summary['peak_gain']:.2f} at {summary['peak_hz']:.1f} Hz; "
          f"wrote {args.out}/frf.h5, frf.png, identify.json")
    return 0


def _identify_on_service(args, ident):
    """(response, table displacement, None) of a characterisation run on ``args.service``."""
    from controller.accuracy.frf import check_frf
    from controller.accuracy.service_identify import identify_on_service, service_identify_seed
    from controller.accuracy.service_runs import simulated_service
    from controller.service.client import OperatorClient

    if args.inner != "paper" or args.plant != "committed":
        raise ValueError("--service identifies the service's own plant and controller parameters; "
                         "--plant and --inner apply offline only")
    client = OperatorClient(args.service, timeout_s=30.0, retries=1)
    try:
        seed = getattr(args, "seed", None)
        if seed is None and simulated_service(client):
            seed = service_identify_seed(args.controller, args.mass)
        frf, rec = identify_on_service(client, ident, mass_kg=args.mass, controller=args.controller,
                                       sensor_seed=seed, timeout_s=max(args.timeout, 2 * ident.duration_s),
                                       provenance={"service": args.service})
    finally:
        client.close()
    check_frf(frf, rate_hz=args.rate_hz, origin=f"service {args.service}")
    return frf, rec["disp_m"], None


def _frf_summary(frf) -> dict:
    band = (frf.f_hz > 10.0) & (frf.f_hz < 35.0)
    i = np.flatnonzero(band)[np.argmax(np.abs(frf.h[band]))]
    return {"gain_1hz": frf.gain_at(1.0), "gain_2hz": frf.gain_at(2.0), "gain_5hz": frf.gain_at(5.0),
            "peak_gain": float(abs(frf.h[i])), "peak_hz": float(frf.f_hz[i]),
            "resolution_hz": float(frf.f_hz[1] - frf.f_hz[0]),
            "min_coherence_0p1_30hz": float(frf.coherence[(frf.f_hz >= 0.1) & (frf.f_hz <= 30)].min()),
            "provenance": frf.provenance}


def _iterate(args) -> int:
    from controller.accuracy.drivefile import DriveFile, save_drive
    from controller.accuracy.frf import check_frf, load_frf, save_frf
    from controller.accuracy.iterate import iterate
    from controller.accuracy.methods import build_case_controller, identify_specimen, make_driver, play
    from controller.accuracy.params import load_accuracy_params
    from controller.accuracy.seeds import run_seed
    from controller.metrics import json_safe
    from controller.motion import prepare, resolve

    _check(args)
    params = load_accuracy_params()
    it = dataclasses.replace(params.iteration, **{k: v for k, v in (("iterations", args.iterations),
                                                                     ("alpha", args.alpha)) if v is not None})
    if not 0 < it.alpha <= 1 or it.iterations < 0:
        raise ValueError("--alpha must be in (0, 1] and --iterations >= 0")
    ident_changes = {k: v for k, v in (("rms_m_s2", args.identify_rms), ("duration_s", args.identify_duration))
                     if v is not None}
    if any(not v > 0 for v in ident_changes.values()):
        raise ValueError("--identify-rms and --identify-duration must be > 0")
    if ident_changes and args.frf is not None:
        raise ValueError("--identify-rms and --identify-duration set the identification iterate runs first; "
                         "--frf names a response already measured")
    id_params = params.with_changes(identification=ident_changes) if ident_changes else params
    motion = prepare(resolve(args.record, args.records_dir), args.rate_hz, scale=args.scale)
    if args.service is not None and args.frf is None:
        frf, _, _ = _identify_on_service(args, id_params.identification)
        save_frf(frf, args.out / "frf.h5")
        print(f"identified on the service: |H| {frf.gain_at(1.0):.2f} at 1 Hz, {frf.gain_at(5.0):.2f} at 5 Hz; "
              f"wrote {args.out}/frf.h5", flush=True)
    elif args.frf is not None:
        frf = load_frf(args.frf)
        # On the service the response names the rig; the service refuses a drive for another.
        rig = frf.provenance.get("rig") if args.service else f"sim:{args.plant}"
        check_frf(frf, rate_hz=args.rate_hz, rig=rig, specimen_mass_kg=args.mass,
                  controller=args.controller, origin=str(args.frf))
    else:
        frf = identify_specimen(args.controller, args.mass, args.plant, args.inner, args.rate_hz, id_params)
    rig = frf.provenance.get("rig", f"sim:{args.plant}") if args.service else f"sim:{args.plant}"
    case = _case(args, motion.name, "iter")
    ctrl = build_case_controller(case)
    base_prov = {"record": motion.name, "rig": rig, "specimen_mass_kg": args.mass,
                 "controller": args.controller, "inner": args.inner, "method": "iter"}
    if args.service is not None:
        run_drive, play_full = _service_runs(args, motion.acc_m_s2, base_prov)
    else:
        def run_drive(drive, k):
            return play(ctrl, drive, make_driver(case, run_seed(motion.name, args.mass, "iter", k)), False).acc_m_s2

        def play_full(drive):
            return play(ctrl, drive, make_driver(case, run_seed(motion.name, args.mass, "iter", "full")), False).acc_m_s2

    def show(k, e):
        print(f"  iteration {k}: NRMS {e:.3f} %", flush=True)

    out = iterate(motion.acc_m_s2, frf, run_drive, params.inverse, it, scale=args.iteration_scale, on_iteration=show)
    prov = {**base_prov, "alpha": it.alpha, "service": args.service,
            "iteration_scale": args.iteration_scale, "iteration_nrms_pct": out.nrms_pct,
            "best_iteration": out.best_iteration, "stopped": out.stopped}
    save_drive(DriveFile(out.full_level_drive_m_s2, np.asarray(motion.acc_m_s2), args.rate_hz, prov),
               args.out / "drive.h5")
    summary = dict(prov)
    if args.iteration_scale < 1.0:
        from controller.metrics import nrms_time_pct
        summary["full_level_nrms_pct"] = nrms_time_pct(motion.acc_m_s2, play_full(out.full_level_drive_m_s2))
    (args.out / "iterate.json").write_text(json.dumps(json_safe(summary), indent=2, allow_nan=False))
    from controller.accuracy import figures
    figures.error_vs_iteration([{"mass_kg": args.mass, "iteration_nrms_pct": out.nrms_pct}],
                               args.out / "iterate.png", f"drive iteration, {motion.name}, {args.mass:.0f} kg")
    print(f"{out.stopped} after {len(out.nrms_pct) - 1} iterations; best iteration {out.best_iteration} "
          f"({min(out.nrms_pct):.3f} %)" + (f"; full level {summary['full_level_nrms_pct']:.3f} %"
                                             if "full_level_nrms_pct" in summary else "")
          + f"; wrote {args.out}/drive.h5, iterate.json, iterate.png")
    return 0 if out.stopped == "completed" else 3


def _service_runs(args, desired_m_s2, prov):
    """(run_drive, play_full) on the service ``args.service`` (controller.accuracy.service_runs)."""
    from controller.accuracy.seeds import run_seed
    from controller.accuracy.service_runs import service_run_drive, simulated_service
    from controller.service.client import OperatorClient

    if args.inner != "paper":
        raise ValueError("--service runs the service's own controller parameters; --inner applies offline only")
    if args.records_dir is None:
        raise ValueError("--service needs --records-dir: the service's [controller] records_dir")
    root = Path(args.records_dir).resolve()
    drive_dir = (args.drive_dir or root / "drives").resolve()
    if root not in drive_dir.parents and drive_dir != root:
        raise ValueError(f"--drive-dir {drive_dir} is not under --records-dir {root}")
    drive_dir.mkdir(parents=True, exist_ok=True)
    client = OperatorClient(args.service, timeout_s=10.0, retries=1)
    desired = np.asarray(desired_m_s2, dtype=float)
    # Fresh sensor noise for every run, seeded as offline (controller/accuracy/seeds.py).
    fresh = simulated_service(client)

    def seed_of(run):
        return run_seed(prov["record"], args.mass, "iter", run) if fresh else None

    iter_drive = service_run_drive(client, root, desired * args.iteration_scale, args.rate_hz, prov,
                                   drive_dir=drive_dir, timeout_s=args.timeout, seed_of=seed_of)
    full_drive = service_run_drive(client, root, desired, args.rate_hz, {**prov, "level": "full"},
                                   drive_dir=drive_dir, label="full", timeout_s=args.timeout,
                                   seed_of=lambda k: seed_of("full"))
    return iter_drive, lambda drive: full_drive(drive, 0)


def run(args: argparse.Namespace) -> int:
    if args._which == "ablate":
        from controller.accuracy.ablate import run as run_ablate
        return run_ablate(args)
    return _identify(args) if args._which == "identify" else _iterate(args)
