"""``shaketable serve --config FILE.toml``: the real-time controller service.

Wires config -> driver -> :class:`~controller.service.core.ServiceCore` ->
:class:`~controller.service.server.OperatorServer` and runs until SIGTERM or SIGINT, then
stops cleanly: the valve is put safe, a run in progress is ended and its recording closed.

Logs are structlog JSON lines on stderr (``[logging] format``; ``--log-format console`` for
a terminal).  What would stop a run (a DAQ backend without nidaqmx, a recording directory
that cannot be written) is logged at once as ``startup_problem``.  Once both sockets are
bound, one ``service_ready`` line names the endpoints and repeats the problems.
"""

from __future__ import annotations

import argparse
import signal
import threading


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, metavar="FILE.toml",
                        help="service configuration (see deploy/config/ for examples)")
    parser.add_argument("--log-format", choices=("json", "console"), default=None,
                        help="override [logging] format")


def run(args: argparse.Namespace) -> int:
    from controller.service.config import configure_logging, load_config

    cfg = load_config(args.config)
    configure_logging(cfg.logging, fmt=args.log_format)

    import structlog

    from controller.service.core import ServiceCore
    from controller.service.server import OperatorServer

    log = structlog.get_logger("controller.service")
    core = ServiceCore(cfg)
    server = OperatorServer(core, cfg.operator)
    core.on_event = server.on_event
    core.on_telemetry = server.on_telemetry
    stop = threading.Event()

    def _on_signal(signum: int, _frame: object) -> None:
        log.info("signal_received", signal=signal.Signals(signum).name)
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, _on_signal)
    core.start()
    try:
        server.start()
        # Every traffic on the operator sockets counts as a heartbeat, not only commands.
        log.info("service_ready", command_endpoint=server.command_endpoint,
                 telemetry_endpoint=server.telemetry_endpoint, state=core.state.value,
                 pid=_pid(), problems=core.problems())
        while not stop.wait(0.5):
            if not core.loop.alive:
                log.error("loop_thread_died", message=core.loop.crashed)
                return 1
    finally:
        try:
            server.stop()
        finally:
            core.close()
    return 0


def _pid() -> int:
    import os

    return os.getpid()
