"""Shared test helpers.

``shared_dir``: the real ground-motion records in ../shared/ground_motions beside the repository.
They are not shipped with the project, so tests that need them skip where the folder is absent.
"""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_GROUND_MOTIONS = REPO_ROOT.parent / "shared" / "ground_motions"
SHARED_SKIP_REASON = "needs ../shared/ground_motions (real records are not shipped with the project)"


def require_shared_dir() -> Path:
    """The records folder, or skip the calling test with the stated reason."""
    if not SHARED_GROUND_MOTIONS.is_dir():
        pytest.skip(SHARED_SKIP_REASON)
    return SHARED_GROUND_MOTIONS


@pytest.fixture
def shared_dir() -> Path:
    return require_shared_dir()


@pytest.fixture
def operator_service(tmp_path):
    """make(sections, timeout_s=10, **core_kwargs) -> (client, core): a ServiceCore (with
    ``core_kwargs``, e.g. a driver_factory) behind a real
    OperatorServer on 127.0.0.1 (OS-chosen ports), the wiring of `shaketable serve`.

    ``sections`` is the service configuration (recording and operator sections are filled
    in); every service made is closed, and its logs captured, when the test ends.
    """
    import dataclasses

    import structlog

    from controller.service.client import OperatorClient
    from controller.service.config import parse_config
    from controller.service.core import ServiceCore
    from controller.service.server import OperatorServer

    any_port = "tcp://127.0.0.1:*"
    opened = []

    def make(sections: dict, timeout_s: float = 10.0, **core_kwargs):
        cfg = parse_config({"recording": {"dir": str(tmp_path / f"runs{len(opened)}")},
                            "operator": {"command_endpoint": any_port, "telemetry_endpoint": any_port},
                            **sections})
        core = ServiceCore(cfg, **core_kwargs)
        server = OperatorServer(core, dataclasses.replace(cfg.operator))
        core.on_event, core.on_telemetry = server.on_event, server.on_telemetry
        core.start()
        server.start()
        client = OperatorClient(server.command_endpoint, timeout_s=timeout_s, retries=1)
        opened.append((client, server, core))
        return client, core

    with structlog.testing.capture_logs():
        yield make
    for client, server, core in opened:
        client.close()
        server.stop()
        core.close()
