"""The ``shaketable`` console script.

Each subcommand lives in its own module, which exposes ``add_arguments(parser)`` and
``run(args) -> int``; this file only routes, so ``shaketable --help`` never imports numba,
zmq or a CAN library.  Errors that a user can fix (bad files, bad config, infeasible records)
reach the terminal as one line naming the problem, with exit status 2 and no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# name -> (module, one-line help).  The module provides add_arguments(p) and run(args).
COMMANDS: dict[str, tuple[str, str]] = {
    "tune": ("controller.tuning", "tune MRAC and TVC gains on the bare table with NAcc1 (differential evolution)"),
    "simulate": ("controller.campaign_cli", "run one record x mass x controller case offline"),
    "campaign": ("controller.campaign_cli", "run the paper's campaign: 10 motions x 5 masses x 4 controllers"),
    "identify": ("controller.accuracy.cli", "identify the closed loop with the specimen mounted (white noise, H1, HDF5)"),
    "iterate": ("controller.accuracy.cli", "iterate the drive of one record: identify, compensate, replay, correct"),
    "ablate": ("controller.accuracy.cli", "ablation study: the campaign on plant variants, and the closed-loop response"),
    "sweep": ("controller.study.sweep", "robustness and comparison studies over plants, motions and controllers"),
    "report": ("controller.report", "metrics and figures from a run recording (HDF5)"),
    "serve": ("controller.service.main", "run the real-time controller service"),
    "ctl": ("controller.service.ctl", "operator console: talk to a running service over ZeroMQ"),
    "console": ("controller.console.cli", "operator console in the browser: live view, controls, run history"),
    "plant-sim": ("plant_sim.hil", "run the hardware-in-the-loop plant simulator on a CAN transport"),
    "demo": ("controller.demo", "one-command HIL demo: simulator + service + operator, then a report"),
}

BENCH: dict[str, tuple[str, str]] = {
    "sim": ("controller.bench", "campaign wall time, real-time factor and controller step cost"),
    "loop": ("controller.service.bench", "fixed-rate loop timing beside cyclictest"),
    "can": ("drivers.bench", "CAN exchange cost, HIL lockstep throughput, real-time mode"),
    "study": ("controller.study.bench", "study cases per second: local Dask cluster against the process pool"),
    "console": ("controller.console.bench", "browser console latency from telemetry to screen"),
}


class UserError(Exception):
    """An error the user can fix; printed as one line."""


def _load(module: str):
    return importlib.import_module(module)


def _first_word(args: list[str]) -> str | None:
    return next((a for a in args if not a.startswith("-")), None)


def _add_table(sub, table: dict[str, tuple[str, str]], chosen: str | None) -> None:
    """One subparser per table row; only the chosen row's module is imported and asked
    for its options, so a broken optional backend cannot break the others."""
    for name, (module, help_) in table.items():
        p = sub.add_parser(name, help=help_, description=help_)
        if name == chosen:
            _load(module).add_arguments(p)
            p.set_defaults(_module=module, _func="run")


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="shaketable",
        description="Two-loop (MRAC + TVC) shaking-table controller: simulation, service, HIL.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    chosen = _first_word(argv)
    _add_table(sub, COMMANDS, chosen)
    bench = sub.add_parser("bench", help="benchmarks (not tests): sim, loop, can, study, console",
                           description="Benchmarks; each writes a JSON file.")
    bsub = bench.add_subparsers(dest="bench", metavar="WHAT")
    bsub.required = True
    _add_table(bsub, BENCH, _first_word(argv[argv.index("bench") + 1:]) if chosen == "bench" else None)
    return parser


def _user_error_types() -> tuple[type[BaseException], ...]:
    """Error types that are the user's to fix: printed as one line, exit 2."""
    types: list[type[BaseException]] = [UserError, FileNotFoundError, PermissionError, ValueError]
    for mod, names in (("controller.base", ("ControllerError",)),
                       ("plant_sim.params", ("ParamsError",)),
                       ("controller.motion.records", ("RecordError",)),
                       ("controller.motion.feasibility", ("InfeasibleRecord",)),
                       ("controller.service.config", ("ConfigError",)),
                       ("drivers.base", ("DriverError",)),
                       ("controller.report", ("ReportError",)),
                       ("controller.service.recorder", ("RecordingError",)),
                       ("controller.console.cli", ("ConsoleConfigError",))):
        try:
            m = importlib.import_module(mod)
        except Exception:  # a module still missing or failing to import must not hide the error
            continue
        types.extend(getattr(m, n) for n in names if hasattr(m, n))
    return tuple(types)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    try:
        return int(getattr(_load(args._module), args._func)(args) or 0)
    except KeyboardInterrupt:
        print("shaketable: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if isinstance(exc, _user_error_types()) and not os.environ.get("SHAKETABLE_DEBUG"):
            print(f"shaketable {args.command}: error: {exc}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
